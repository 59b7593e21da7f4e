"""Estimation layer: the EKF on the augmented state and its measurement synthesis."""
