# EuRoC MAV, cam0 + cam1
pipeline:
  cameras: stereo
