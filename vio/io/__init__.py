"""Sequence and file I/O: ASL folders, bags, calibration, track files, covariance files."""
