# EuRoC MAV, cam0 only (752x480 @ 20 Hz, ADIS16448 at 200 Hz)
pipeline:
  cameras: mono
