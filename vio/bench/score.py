"""Estimates against the truth, through :mod:`vio.eval`.

:func:`score` takes an estimate and the truth at the same instants (associated, pose by pose):

* ATE: the estimate aligned to the truth by SE(3) (:func:`vio.eval.align.fit_alignment`, Umeyama without
  scale), then the RMSE of the position errors [m] and of the rotation angles [deg]
  (:func:`vio.eval.metrics.ate_errors`);
* NEES (:func:`vio.eval.metrics.nees`): the truth moved into the filter's gauge — the yaw and translation that
  put the true pose at the first estimate onto that estimate (:func:`vio.eval.align.truth_in_gauge`); roll and
  pitch errors stay, they are observable — against the estimate's covariances.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vio.errors import InputError
from vio.eval.align import fit_alignment, truth_in_gauge
from vio.eval.metrics import Nees, ate_errors, error_stats, nees
from vio.trajectory import Trajectory


@dataclass
class Score:
    """``ate_m``, ``rot_deg``: RMSE after the SE(3) alignment; ``nees``: per pose (NaN where no covariance),
    truth in the gauge; ``aligned``: the estimate after the alignment; ``truth_in_gauge``: the truth moved into
    the filter's frame."""

    ate_m: float
    rot_deg: float
    nees: Nees | None
    aligned: Trajectory
    truth_in_gauge: Trajectory

    @property
    def nees_pos(self) -> float:
        """Mean position NEES (3 dof)."""
        return float(np.mean(self.nees.pos)) if self.nees is not None else float("nan")

    @property
    def nees_rot(self) -> float:
        """Mean orientation NEES (3 dof)."""
        return float(np.mean(self.nees.rot)) if self.nees is not None else float("nan")


def score(est: Trajectory, truth: Trajectory) -> Score:
    """ATE and NEES of ``est`` against ``truth`` at the same instants (module docstring)."""
    if len(est) != len(truth) or len(est) == 0:
        raise InputError(f"score needs an estimate and a truth of the same non-zero length, got {len(est)} and "
                         f"{len(truth)}")
    aligned = fit_alignment(est.positions_xyz, truth.positions_xyz, "se3").apply(est)
    trans, rot = ate_errors(aligned, truth)
    gauge = truth_in_gauge(est, truth)
    return Score(error_stats(trans)["rmse"], error_stats(rot)["rmse"], nees(est, gauge), aligned, gauge)
