"""The simulated robot: a skid-steer Jackal in an indoor room, with VIO labels."""
