"""The benchmarks' shared harness (the scripts in ``benchmarks/`` and the back-end tests use it).

* :mod:`vio.bench.scenarios`: where the shared data lives, simulated features-only sequences along the EuRoC
  ground truths from a static start, frames without features;
* :mod:`vio.bench.runs`: a sequence replayed through an estimator as a live run feeds it (IMU up to each
  frame, aiding measurements by arrival, then the tracks), its estimates collected with their CPU time;
* :mod:`vio.bench.score`: estimates against the truth through :mod:`vio.eval` (ATE after SE(3) alignment,
  NEES with the truth moved into the filter's gauge);
* :mod:`vio.bench.zupt`: the stop-and-go scenario of the zero-velocity update;
* :mod:`vio.bench.table`: Markdown tables.
"""
