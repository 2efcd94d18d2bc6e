"""Inference: integrates the model's δx per sample into corrected odometry, plus wheel and EKF baselines."""
