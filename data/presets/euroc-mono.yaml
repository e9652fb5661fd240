# EuRoC MAV, cam0 only (752x480 @ 20 Hz, ADIS16448 at 200 Hz)
pipeline:
  cameras: mono
backend:
  # Rotor vibration on the EuRoC MAV: at rest the ADIS16448 shows 0.2-0.5 m/s² accelerometer std.
  init:
    max_accel_std: 0.5
    max_gyro_std: 0.05
