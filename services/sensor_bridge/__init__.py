"""The sensor bridge: the simulated Jackal (simulator.py) and the node that publishes its samples."""
