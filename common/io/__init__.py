"""Data on disk: fused MCAP streams, ROS bags and their fusion to 25 Hz, recordings, TUM files."""
