"""The learned odometry: model, prior, normalisation, windows and targets, the online loop, snapshots."""
