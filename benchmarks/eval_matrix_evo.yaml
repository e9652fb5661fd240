# Example matrix for `vio bench` (kind "eval"): evo's test trajectories against their ground truth,
# SE(3) and Sim(3) alignment as two "configs". Run:
#   .venv/bin/vio bench benchmarks/eval_matrix_evo.yaml --workers 2 --out /tmp/bench-evo
kind: eval
name: evo-test-trajectories
options: {max_dt_s: 0.01}
sequences:
  V1_02:
    reference: ../../shared/data/eval/evo/V102_groundtruth.csv
    estimate: ../../shared/data/eval/evo/V102.txt
  fr2_desk:
    reference: ../../shared/data/eval/evo/fr2_desk_groundtruth.txt
    estimate: ../../shared/data/eval/evo/fr2_desk_ORB.txt
  KITTI_00:
    reference: ../../shared/data/eval/evo/KITTI_00_gt.txt
    estimate: ../../shared/data/eval/evo/KITTI_00_ORB.txt
configs:
  se3: {options: {align: se3}}
  sim3: {options: {align: sim3}}
seeds: 1
