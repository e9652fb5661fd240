# EuRoC MAV, cam0 + cam1
pipeline:
  cameras: stereo
backend:
  # Rotor vibration on the EuRoC MAV: at rest the ADIS16448 shows 0.2-0.5 m/s² accelerometer std.
  init:
    max_accel_std: 0.5
    max_gyro_std: 0.05
