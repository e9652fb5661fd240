"""Evaluation of the zero-velocity update on a simulated stop-and-go run (tests and ``benchmarks/zupt_bench.py``).

Runs a :class:`~vio.sim.analytic.SyntheticSequence` made with a
:class:`~vio.sim.analytic.StopAndGoTrajectory` through the :class:`~backend.estimator.Estimator`, records
per frame whether the ZUPT fired, and measures against the truth:

* position drift over the standstill: ``|p̂(t_end) − p̂(t_start)|`` at the frames nearest the ends of the
  exact standstill (the truth does not move there, so this is also the change of the error — MSCKF
  corrections of the error the stop began with count too), and the gauge-aligned position error at
  the start and at the end of the stop; the drift after ``settle_s`` (2 s) into the stop, when the
  corrections of the velocity error the filter carried into the stop are done;
* detection: frames flagged still while the truth moves (false positives, also counted only above
  1 cm/s), still frames not flagged (missed), latency from the start of the standstill to the first
  flagged frame and from its end to the first unflagged frame;
* ATE (SE(3)-aligned) of the whole run, position / orientation NEES over the standstill, P SPD.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from backend.estimator import Estimator, EstimatorConfig
from vio.bench.runs import Step, record, truth_trajectory
from vio.bench.score import score
from vio.calib import Calibration
from vio.sim.analytic import AnalyticTrajectory, StopAndGoTrajectory, SyntheticSequence

Array = NDArray[np.float64]


@dataclass
class StopRunResult:
    t_s: Array                  # frame times [s] from the start of the sequence (frames with an estimate)
    p: Array                    # estimated positions (N, 3)
    flagged: NDArray[np.bool_]  # ZUPT applied at the frame
    truth_still: NDArray[np.bool_]
    truth_speed: Array
    drift_m: float              # |p̂(t_end) − p̂(t_start)| over the standstill
    err_start_m: float          # gauge-aligned position error at the start of the standstill
    err_end_m: float            # ... and at its end
    drift_max_m: float          # max |p̂(t) − p̂(t_start)| within the standstill
    drift_settled_m: float      # |p̂(t_end) − p̂(t_start + settle_s)|: after the entry corrections
    false_pos: int              # flagged while the truth moves
    false_pos_fast: int         # flagged while the truth moves faster than 1 cm/s
    max_speed_flagged: float    # largest true speed at a flagged frame [m/s]
    missed: int                 # still frames not flagged
    n_still: int
    latency_on_s: float         # first flagged frame after the standstill begins (inf: never)
    latency_off_s: float        # first unflagged frame after the standstill ends (inf: never)
    ate_m: float
    ate_deg: float
    nees_p_stop: float
    nees_th_stop: float
    spd: bool
    ms_per_frame: float


def run_stop_and_go(seq: SyntheticSequence, traj: AnalyticTrajectory, calib: Calibration,
                    config=None, settle_s: float = 2.0) -> StopRunResult:
    """Feed ``seq`` (generated with ``traj``) through the estimator and evaluate the stop (module doc).

    ``traj`` may be any :class:`AnalyticTrajectory`; without a :class:`StopAndGoTrajectory` standstill in
    the run the stop metrics are NaN (the detection counts still apply)."""
    est = Estimator(calib, config or EstimatorConfig())
    flags: list[bool] = []
    spd = True

    def on_step(step: Step) -> None:
        nonlocal spd
        if step.estimate is None:
            return
        flags.append(bool(est.zupt_active))
        if step.index % 20 == 0:
            # the newest clone may equal the IMU pose exactly (P only semi-definite): test the rest
            spd &= est.sm.is_spd(exclude=[next(reversed(est.sm.clones.values()))] if est.sm.clones else [])

    rec = record(est, seq.imu, seq.frames, on_step=on_step)
    ks, p = rec.frames, rec.estimate.positions_xyz
    flagged = np.asarray(flags)
    t_s = (seq.truth_t_ns[ks] - seq.truth_t_ns[0]) * 1e-9
    tr = traj.evaluate(t_s)
    speed = np.linalg.norm(tr["v"], axis=1)
    still = (speed == 0.0) & (np.linalg.norm(tr["w"], axis=1) == 0.0)
    t1, t2 = traj.stop_interval_s if isinstance(traj, StopAndGoTrajectory) else (np.inf, np.inf)
    eps = 1e-6
    in_stop = (t_s >= t1 - eps) & (t_s <= t2 + eps)
    i0, i1 = np.flatnonzero(in_stop)[[0, -1]] if in_stop.any() else (None, None)
    nan = float("nan")
    sc = score(rec.estimate, truth_trajectory(rec.estimate.t_ns, seq.truth_R[ks], seq.truth_p[ks]))
    pg, n_p, n_t = sc.truth_in_gauge.positions_xyz, sc.nees.pos, sc.nees.rot
    on = np.flatnonzero(flagged & (t_s >= t1 - eps))
    off = np.flatnonzero(~flagged & (t_s > t2 + eps))
    has_stop = i0 is not None
    return StopRunResult(
        t_s, p, flagged, still, speed,
        drift_m=float(np.linalg.norm(p[i1] - p[i0])) if has_stop else nan,
        err_start_m=float(np.linalg.norm(p[i0] - pg[i0])) if has_stop else nan,
        err_end_m=float(np.linalg.norm(p[i1] - pg[i1])) if has_stop else nan,
        drift_max_m=float(np.linalg.norm(p[i0:i1 + 1] - p[i0], axis=1).max()) if has_stop else nan,
        drift_settled_m=float(np.linalg.norm(p[i1] - p[np.argmin(np.abs(t_s - t1 - settle_s))])) if has_stop else nan,
        false_pos=int(np.sum(flagged & ~still)),
        false_pos_fast=int(np.sum(flagged & (speed > 0.01))),
        max_speed_flagged=float(speed[flagged].max()) if flagged.any() else 0.0,
        missed=int(np.sum(~flagged & still & in_stop)),
        n_still=int(np.sum(still & in_stop)),
        latency_on_s=float(t_s[on[0]] - t1) if on.size else np.inf,
        latency_off_s=float(t_s[off[0]] - t2) if off.size else np.inf,
        ate_m=sc.ate_m, ate_deg=sc.rot_deg,
        nees_p_stop=float(n_p[in_stop].mean()) if has_stop else nan,
        nees_th_stop=float(n_t[in_stop].mean()) if has_stop else nan,
        spd=bool(spd), ms_per_frame=1e3 * float(rec.cpu_s.sum()) / max(len(seq.frames), 1))
