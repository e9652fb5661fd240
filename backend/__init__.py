"""Filters: KF/EKF, IMU propagation, the MSCKF and its updaters. Never imports ``frontend``."""
