# TUM-VI IMU (Bosch BMI160, 200 Hz): noise densities of the dataset's published Kalibr imu.yaml.
imu0:
  accelerometer_noise_density: 0.0028
  accelerometer_random_walk: 0.00086
  gyroscope_noise_density: 0.00016
  gyroscope_random_walk: 2.2e-05
  rostopic: /imu0
  update_rate: 200.0
