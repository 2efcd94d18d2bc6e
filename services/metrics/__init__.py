"""Metrics: rolling Segment Error and m-ATE of every odometry source against the VIO labels."""
