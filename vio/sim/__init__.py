"""The simulator: rendered stereo images + IMU (lecture error model) along any trajectory, in an ideal or a
realistic world (``SimConfig(realism="real")``: measured IMU vibration, drifting tracks with outliers), on any
rig (``rig="euroc"``, ``"tumvi"`` or a calibration file).

``simulate(SimConfig(...), out_dir)`` writes an ASL sequence with exact ground truth;
``make_sequence_in_memory(SimConfig(...))`` keeps everything in memory (images rendered on demand).
See docs/simulator.md.
"""

from vio.sim.features import TrackOptions
from vio.sim.realism import VibrationOptions
from vio.sim.simulate import (
    SimConfig,
    SimResult,
    load_sim_config,
    make_sequence_in_memory,
    simulate,
    simulate_imu,
)

__all__ = ["SimConfig", "SimResult", "TrackOptions", "VibrationOptions", "load_sim_config", "make_sequence_in_memory",
           "simulate", "simulate_imu"]
