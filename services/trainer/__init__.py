"""Trainer: learns the odometry correction online from the fused stream, publishes snapshots."""
