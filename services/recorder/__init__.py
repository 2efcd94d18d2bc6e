"""The recorder: Zenoh streams → MCAP (`odomlearn record`), and trajectories out (`odomlearn export`)."""
