"""The real EuRoC still slice with the default configuration: what a new user with EuRoC data tries first."""

from __future__ import annotations

import numpy as np
from conftest import shared_path

import vio
from vio.config import load_config


def test_real_still_slice_starts_by_itself_and_stays_put():
    """95 real stereo frames while the MAV stands with its rotors on: the default configuration initialises within
    2 s of the first frame (0.95 s: every frame after it has a pose) and the estimate moves less than 2 cm."""
    seq = shared_path("euroc", "V1_01_easy_micro")
    res = vio.run(seq, load_config(None).replace(pipeline={"progress": False}))
    s = res.summary
    assert s["status"] == "finished"
    assert s["initialised_at_s"] is not None and s["initialised_at_s"] <= 2.0
    traj = res.trajectory()
    moved = np.linalg.norm(traj.positions_xyz - traj.positions_xyz[0], axis=1).max()
    assert len(traj.t_ns) >= 70 and moved < 0.02
