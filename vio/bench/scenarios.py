"""Benchmark scenarios: simulated sequences along the EuRoC ground truths of the shared data
(:mod:`vio.bench.paths`).

:func:`euroc_features` simulates a features-only sequence
(EuRoC rig and ADIS16448 noise, 200 features) along one EuRoC ground truth, starting :func:`motion_start_s`
seconds in: a few seconds before the device first moves off, so that the filter starts static.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from vio.bench.paths import EUROC_GT, REPO, SHARED_DATA, shared_path
from vio.errors import InputError
from vio.sim import SimConfig, SimResult, make_sequence_in_memory

__all__ = ["EUROC_GT", "EUROC_SEQUENCES", "REPO", "SHARED_DATA", "blank_features", "euroc_features",
           "euroc_groundtruth", "motion_start_s", "shared_path"]

#: The back-end benchmark sequences: short name -> ground-truth file in :data:`EUROC_GT`.
EUROC_SEQUENCES = {"V1_01": "V1_01_easy.txt", "V1_02": "V1_02_medium.txt", "V2_01": "V2_01_easy.txt",
                   "MH_01": "MH_01_easy.txt"}


def euroc_groundtruth(name: str) -> Path:
    """The ground-truth file of a benchmark sequence (a key of :data:`EUROC_SEQUENCES`)."""
    if name not in EUROC_SEQUENCES:
        raise InputError(f"unknown sequence '{name}' (expected one of {', '.join(EUROC_SEQUENCES)})")
    return shared_path("groundtruth", "euroc_mav", EUROC_SEQUENCES[name])


def motion_start_s(path: str | Path, lead_s: float = 3.0) -> float:
    """Start the window ``lead_s`` before the device first moves after a still period (static init)."""
    d = np.loadtxt(path)
    t = d[:, 0] - d[0, 0]
    v = np.linalg.norm(np.diff(d[:, 1:4], axis=0), axis=1) / np.maximum(np.diff(t), 1e-6)
    tv = t[1:]
    still_since = None
    for k in range(tv.size):
        if v[k] < 0.05:
            still_since = tv[k] if still_since is None else still_since
        else:
            if still_since is not None and tv[k] - still_since >= lead_s:
                return float(max(tv[k] - lead_s, 0.0))
            still_since = None
    return 0.0


def euroc_features(name: str, *, stereo: bool, duration_s: float | None, seed: int, **options: Any) -> SimResult:
    """A features-only simulation along the EuRoC ground truth ``name`` from :func:`motion_start_s`;
    ``duration_s`` None: to the end of the ground truth (or of ``real_imu``). ``options``: further
    :class:`vio.sim.SimConfig` fields (``time_offset_s``, ``imu_error``, ``real_imu``, ...)."""
    path = euroc_groundtruth(name)
    return make_sequence_in_memory(SimConfig(trajectory=str(path), start_s=motion_start_s(path),
                                             duration_s=duration_s, features_only=True, stereo=stereo, seed=seed,
                                             **options))


def blank_features(res: SimResult, t0_s: float, t1_s: float) -> None:
    """Remove every feature of the frames ``t0_s <= t < t1_s`` (seconds from the first frame) in place: what a
    front end gives for blank images (the features-only simulator renders none)."""
    t_rel = (res.camera_times_ns - res.camera_times_ns[0]) * 1e-9
    for k, fr in enumerate(res.tracks or []):
        if t0_s <= t_rel[k] < t1_s:
            for c in fr.cameras.values():
                keep = np.zeros(len(c), dtype=bool)
                c.ids, c.uv, c.xy = c.ids[keep], c.uv[keep], c.xy[keep]
                if c.ages is not None:
                    c.ages = c.ages[keep]
