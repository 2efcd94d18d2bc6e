"""Odometry without learning: SE(2), the robot description, kinematics, the EKF baseline, metrics."""
