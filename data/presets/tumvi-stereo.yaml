# TUM-VI (512x512 @ 20 Hz, fisheye/equidistant lenses, BMI160 at 200 Hz)
pipeline:
  cameras: stereo
