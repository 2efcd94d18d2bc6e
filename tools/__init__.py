"""Command-line tools that are not Zenoh services: the `odomlearn` dispatcher, launcher, evaluation, import/export."""
