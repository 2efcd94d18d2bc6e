"""The odomlearn processes: sensor bridge, trainer, inference, metrics, router, launcher."""
