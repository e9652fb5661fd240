"""The simulator: rendered stereo images + IMU (lecture error model) along any trajectory.

``simulate(SimConfig(...), out_dir)`` writes an ASL sequence with exact ground truth;
``make_sequence_in_memory(SimConfig(...))`` keeps everything in memory (images rendered on demand).
See docs/simulator.md.
"""

from vio.sim.features import TrackOptions
from vio.sim.simulate import SimConfig, SimResult, make_sequence_in_memory, simulate

__all__ = ["SimConfig", "SimResult", "TrackOptions", "make_sequence_in_memory", "simulate"]
