# The whole pipeline (rendered images -> front end -> MSCKF) on simulated 60 s sequences along EuRoC ground
# truths (EuRoC rig, ADIS16448 noise), stereo and mono; V1_01 also with its whole recorded IMU replayed.
# The V sequences start with the drone standing on the ground (static initialisation); MH_01's ground truth
# starts in flight at 0.5 m/s (dynamic initialisation). Run:
#   .venv/bin/vio bench benchmarks/pipeline_matrix.yaml --workers 2 --out /tmp/bench-pipeline
kind: simulate_run
name: pipeline-euroc-sim-60s
options: {align: se3}
sequences:
  V1_01: {trajectory: ../../shared/data/groundtruth/euroc_mav/V1_01_easy.txt, duration: 60}
  V1_02: {trajectory: ../../shared/data/groundtruth/euroc_mav/V1_02_medium.txt, duration: 60}
  V2_01: {trajectory: ../../shared/data/groundtruth/euroc_mav/V2_01_easy.txt, duration: 60}
  MH_01: {trajectory: ../../shared/data/groundtruth/euroc_mav/MH_01_easy.txt, duration: 60}
  V1_01_real_imu:
    trajectory: ../../shared/data/groundtruth/euroc_mav/V1_01_easy.csv
    real_imu: ../../shared/data/euroc/V1_01_easy_micro/mav0/imu0/data.csv
    duration: 60
configs:
  stereo: {path: sim, cameras: stereo}
  mono: {path: sim, cameras: mono}
seeds: 1
