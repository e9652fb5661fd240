# Sequences written by `vio simulate` (EuRoC rig, rendered images, exact truth)
pipeline:
  cameras: auto
