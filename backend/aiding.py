"""Aiding measurements and motion constraints for the MSCKF: position fixes, ranges, path limits.

The lecture's inertial integration takes corrections from GPS, image processing and range-based
positioning (WiFi / UWB lateration), and uses the degrees of freedom of the carrier (a car on the
ground, a vehicle on a known path). This module adds them to :class:`backend.estimator.Estimator`
without touching it: :class:`AidedEstimator` subclasses it.

Measurement models (``R = R_GI``, ``p = p_IinG``, right perturbation ``R = R̂ Exp(δθ)``):

* position fix of an antenna at ``l = p_AinI``: ``z = p + R l + n``, ``n ~ N(0, Σ)`` (3x3);
  ``H_θ = -R [l]×``, ``H_p = I``;
* range to an anchor ``a``: ``z = ||p + R l - a|| + n``; with ``u = (p + R l - a) / ||·||``:
  ``H_p = uᵀ``, ``H_θ = -uᵀ R [l]×``;
* non-holonomic constraint (ground vehicle, vehicle frame ``V`` with ``R_IV``): the lateral and vertical
  body velocity ``e_{y,z}ᵀ R_IVᵀ Rᵀ v ≈ 0``; ``H_v = S R_IVᵀ Rᵀ``, ``H_θ = S R_IVᵀ [Rᵀ v]×``;
* planar motion: ``p_z ≈ z₀``;
* path matching (1 DoF along a known polyline): ``N (p - c) ≈ 0`` with ``c`` the closest path point and
  ``N`` (2x3) the two unit normals of the path's tangent at ``c``; ``H_p = N`` (moving ``p`` along a
  normal does not move ``c``).

Every update is gated by the Mahalanobis distance ``rᵀ S⁻¹ r < χ²_q(dof)`` (``q = gate_prob``, 95 %
by default) and counted (``used``, ``rejected``, ...) in :attr:`AidedEstimator.aiding_stats`.

**Late measurements (latency) — the choice made here.** The MSCKF keeps pose clones keyed by time
(``StateManager.clones``) and, after each frame, the IMU state sits at the newest clone's time. A
measurement stamped ``t_m`` is applied *at its own time*:

* ``t_oldest ≤ t_m ≤ t_newest`` (inside the window): to the pose at ``t_m`` linearly interpolated
  between the two neighbouring clones (position linearly, orientation by ``R₀ Exp(s Log(R₀ᵀR₁))``),
  with Jacobians with respect to both clones; the correlated update corrects the current IMU state
  through the cross-covariances. A measurement exactly at a clone time uses that clone alone.
* ``t_m > t_newest`` (newer than the last frame): it is kept pending and applied, the same way, right
  after the next frame's clone is added — it then lies inside the window. This trades one frame of
  delay (50 ms at 20 Hz) for not having to clone on demand or re-propagate; nothing is lost because
  the result at the next frame is the same as an update at ``t_m`` followed by propagation.
* ``t_m < t_oldest``: too old for the window; dropped and counted as ``too_old``.

``timing="arrival"`` instead applies every measurement to the newest pose as soon as it arrives (what a
filter without clones would do) — kept for comparison; the tests show it is worse.

Linearisation: the aiding Jacobians use the current estimates (not first estimates). Position fixes
and ranges make global position and (with motion) yaw observable, so there is no null space to
protect; the MSCKF's own FEJ is unaffected.

Frames: fixes, anchors and paths are in the aiding frame ``G``. The estimator initialises with zero
yaw and position (a gauge), so before aiding can be used the filter's frame must be tied to ``G``:
:meth:`AidedEstimator.set_initial_pose` (heading from a compass or a known start, position from the
first fix or :func:`trilaterate`) rotates/translates the state at initialisation and gives it a prior;
without it (``aiding.auto_align``) :class:`FrameAligner` fits yaw + translation from the first measurements
and the filter's own poses, the estimator moves itself into ``G`` and reports the move as a
:class:`vio.types.FrameChange` event (``AidedEstimator.take_events``).
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from backend.config import AidingConfig, EstimatorConfig
from backend.estimator import Estimator
from backend.state import Block, ImuState
from vio.calib import Calibration
from vio.errors import AlignmentError, ConfigError, EstimationError
from vio.geometry import align_posyaw, hat, interpolate_pose, rot_z, yaw_of
from vio.io.aiding import AidingData, PositionFix, RangeMeasurement
from vio.stats import chi2
from vio.types import Estimate, Event, FrameChange, FrameTracks

log = logging.getLogger(__name__)
Array = NDArray[np.float64]

__all__ = ["AidedEstimator", "AidingConfig", "FrameAligner", "FrameFit", "PathPolyline", "PositionFix",
           "RangeMeasurement", "antenna_model",
           "body_velocity_model", "chi2_gate", "range_model", "trilaterate"]


@lru_cache(maxsize=256)
def chi2_gate(prob: float, dof: int) -> float:
    """``χ²`` quantile ``prob`` with ``dof`` degrees of freedom (the Mahalanobis gate)."""
    return float(chi2.ppf(prob, dof))


# ----------------------------------------------------------------------------------------------
# measurement models (pure functions; the tests check the Jacobians numerically)
def antenna_model(R: Array, p: Array, lever: Array) -> tuple[Array, Array, Array]:
    """``h = p + R l`` and its Jacobians ``H_θ = -R [l]×``, ``H_p = I`` (3x3 each)."""
    lever = np.asarray(lever, dtype=float)
    return p + R @ lever, -R @ hat(lever), np.eye(3)


def range_model(R: Array, p: Array, lever: Array, anchor: Array) -> tuple[float, Array, Array]:
    """``h = ||p + R l - a||`` and its Jacobians ``H_θ (1,3)``, ``H_p (1,3)``."""
    q, A_th, _ = antenna_model(R, p, lever)
    d = q - anchor
    h = float(np.linalg.norm(d))
    if h < 1e-6:
        raise EstimationError("range Jacobian undefined at the anchor position")
    u = d / h
    return h, (u @ A_th)[None, :], u[None, :]


def body_velocity_model(R: Array, v: Array, R_IV: Array) -> tuple[Array, Array, Array]:
    """Velocity in the vehicle frame ``h = R_IVᵀ Rᵀ v`` and ``H_θ = R_IVᵀ [Rᵀ v]×``, ``H_v = R_IVᵀ Rᵀ``."""
    vb = R.T @ v
    return R_IV.T @ vb, R_IV.T @ hat(vb), R_IV.T @ R.T


class PathPolyline:
    """A known path as a polyline ``points (N,3)`` in ``G``; closest point and normal directions."""

    def __init__(self, points: Array) -> None:
        P = np.asarray(points, dtype=float).reshape(-1, 3)
        if P.shape[0] < 2 or not np.all(np.isfinite(P)):
            raise ConfigError("a path needs at least 2 finite points")
        d = np.diff(P, axis=0)
        keep = np.r_[True, np.linalg.norm(d, axis=1) > 1e-9]
        P = P[keep]
        if P.shape[0] < 2:
            raise ConfigError("a path needs at least 2 distinct points")
        self.points = P
        self.d = np.diff(P, axis=0)
        self.L = np.linalg.norm(self.d, axis=1)
        self.s = np.r_[0.0, np.cumsum(self.L)]          # arc length at each point

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def closest(self, p: Array, hint_s: float | None = None, window_m: float = np.inf
                ) -> tuple[int, Array, Array, float]:
        """Closest point on the segments whose arc length lies within ``window_m`` of ``hint_s``.

        Returns ``(segment, c, unit tangent, arc length of c)``. The window keeps the match on the
        right branch where the path crosses itself.
        """
        k0, k1 = 0, len(self.L)
        if hint_s is not None and np.isfinite(window_m):
            k0 = max(int(np.searchsorted(self.s, hint_s - window_m, side="right")) - 1, 0)
            k1 = min(int(np.searchsorted(self.s, hint_s + window_m, side="left")) + 1, len(self.L))
        A = self.points[k0:k1]
        D = self.d[k0:k1]
        u = np.clip(np.einsum("ij,ij->i", p - A, D) / self.L[k0:k1] ** 2, 0.0, 1.0)
        C = A + u[:, None] * D
        j = int(np.argmin(np.linalg.norm(p - C, axis=1)))
        k = k0 + j
        return k, C[j], D[j] / self.L[k0 + j], float(self.s[k] + u[j] * self.L[k])

    @staticmethod
    def normals(tangent: Array) -> Array:
        """Two unit normals ``(2,3)`` of ``tangent``: the horizontal one first, then ``t × n₁``."""
        e = np.array([0.0, 0.0, 1.0]) if abs(tangent[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        n1 = np.cross(e, tangent)
        n1 /= np.linalg.norm(n1)
        return np.stack([n1, np.cross(tangent, n1)])

    def residual(self, p: Array, hint_s: float | None = None, window_m: float = np.inf
                 ) -> tuple[Array, Array, float]:
        """``h = N (p - c)`` (2,), ``H_p = N`` (2,3) and the arc length of the match."""
        _, c, t, s = self.closest(p, hint_s, window_m)
        N = self.normals(t)
        return N @ (p - c), N, s


def trilaterate(anchors: Array, ranges: Array, x0: Array | None = None, iterations: int = 20) -> Array:
    """Least-squares position from ranges to ≥ 3 anchors (Gauss-Newton from ``x0``, default the anchors'
    centroid). Coplanar anchors leave a mirror ambiguity: pass ``x0`` on the right side."""
    A = np.asarray(anchors, dtype=float).reshape(-1, 3)
    r = np.asarray(ranges, dtype=float).reshape(-1)
    if A.shape[0] < 3:
        raise EstimationError("trilateration needs at least 3 ranges")
    x = A.mean(axis=0) if x0 is None else np.asarray(x0, dtype=float).copy()
    for _ in range(iterations):
        d = x - A
        n = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
        J = d / n[:, None]
        dx, *_ = np.linalg.lstsq(J, r - n, rcond=None)
        x = x + dx
        if np.linalg.norm(dx) < 1e-9:
            break
    return x


# ----------------------------------------------------------------------------------------------
class AidedEstimator(Estimator):
    """:class:`Estimator` plus position fixes, ranges and motion constraints.

    Feed IMU and tracks as usual and, in arrival order, :meth:`feed_aiding` (or :meth:`feed_position_fix` /
    :meth:`feed_range`); see the module docstring for when each is applied.

    **Frames.** Fixes, anchors and paths are in the aiding frame ``G``. The filter's frame is tied to ``G`` by
    :meth:`set_initial_pose` or by starting it from a given state (:meth:`initialize`); otherwise it
    initialises in its own gauge and, with ``aiding.auto_align`` (the default), aligns itself: until then
    every fix / range is only buffered in a :class:`FrameAligner` (status ``"buffered"``), together with the
    filter's own poses; once the fit is good enough the whole state moves into ``G``
    (:meth:`apply_frame_alignment`) and the move is reported by :meth:`take_events` as a
    :class:`vio.types.FrameChange` (kind ``aligned``) for the poses given before it, so that the outputs can
    be moved too. ``carry_from``: the estimator this one replaces after a filter reset (its counts and
    alignments continue in :meth:`summary`).
    """

    def __init__(self, calib: Calibration, config: EstimatorConfig | None = None,
                 aiding: AidingConfig | None = None, anchors: dict[int, Array] | None = None,
                 path: Array | None = None, R_IV: Array | None = None,
                 carry_from: AidedEstimator | None = None) -> None:
        super().__init__(calib, config)
        self.aiding = aiding or AidingConfig()
        self.aiding.validate()
        self.anchors = {int(k): np.asarray(v, dtype=float).reshape(3) for k, v in (anchors or {}).items()}
        if path is None and self.aiding.path_file:
            from vio.trajectory import read_trajectory

            path = read_trajectory(self.aiding.path_file).positions_xyz
        self.path = PathPolyline(path) if path is not None else None
        self.R_IV = np.asarray(R_IV, dtype=float) if R_IV is not None else self.aiding.R_IV()
        self._gnss_lever = np.asarray(self.aiding.gnss_lever_arm, dtype=float)
        self._uwb_lever = np.asarray(self.aiding.uwb_lever_arm, dtype=float)
        self._pending: list[PositionFix | RangeMeasurement] = []
        self._initial_pose: tuple[Array, Array, float, float] | None = None
        self._started = False
        self._path_s: float | None = None
        self._planar_z: float | None = self.aiding.planar_height
        self._frames_since_init = 0
        self.aiding_stats: dict[str, Counter] = {k: Counter() for k in ("fix", "range", "nhc", "planar", "path")}
        self.nis: dict[str, list[float]] = {k: [] for k in self.aiding_stats}
        #: per fix/range decision: ``(kind, t_ns, status)``, status ``used``/``rejected``/``too_old``
        self.decisions: list[tuple[str, int, str]] = []
        # automatic frame alignment (see the class docstring)
        self.aligner = FrameAligner(self.aiding, self.anchors, self.offset_ns) if self.aiding.auto_align else None
        self._frame_given = False
        #: the automatic alignment of this filter (None: not aligned yet)
        self.alignment: FrameFit | None = None
        #: the measurements buffered for the automatic alignment
        self.buffered = 0
        self._frames_since_try = 0
        self._first_pose_ns: int | None = None
        self._aiding_events: list[Event] = []
        self._carried = _Totals.of(carry_from)

    @classmethod
    def for_data(cls, calib: Calibration, config: EstimatorConfig | None, aiding: AidingConfig | None,
                 data: AidingData, carry_from: AidedEstimator | None = None) -> AidedEstimator:
        """An estimator for a sequence's aiding data (``vio.io.aiding.read_aiding``): its anchors, and the lever
        arms of its ``sensor.yaml`` files in place of the configured ones (the sequence's calibration wins,
        as for the cameras)."""
        a = aiding or AidingConfig()
        over: dict[str, tuple[float, ...]] = {}
        if data.fixes:
            over["gnss_lever_arm"] = tuple(float(v) for v in data.gnss_lever_arm)
        if data.ranges:
            over["uwb_lever_arm"] = tuple(float(v) for v in data.uwb_lever_arm)
        return cls(calib, config, replace(a, **over), anchors=data.anchors, carry_from=carry_from)

    # ------------------------------------------------------------------------------------------
    def set_initial_pose(self, R_GI: Array, p_IinG: Array, sigma_yaw_rad: float, sigma_p: float) -> None:
        """Tie the filter's frame to the aiding frame at initialisation.

        The heading of ``R_GI`` (roll and pitch still come from gravity) and ``p_IinG`` become the
        initial state, with prior standard deviations ``sigma_yaw_rad`` and ``sigma_p`` (per axis).
        Call before the first frame.
        """
        if self.initialized:
            raise EstimationError("set_initial_pose() must be called before initialisation")
        if sigma_yaw_rad < 0 or sigma_p < 0:
            raise ConfigError("prior standard deviations must not be negative")
        self._initial_pose = (np.asarray(R_GI, dtype=float), np.asarray(p_IinG, dtype=float).reshape(3),
                              float(sigma_yaw_rad), float(sigma_p))
        self._frame_given = True

    def initialize(self, t_ns: int, R_GI: Array, p_IinG: Array, v_IinG: Array, bg: Array | None = None,
                   ba: Array | None = None, P_imu: Array | None = None) -> None:
        """:meth:`Estimator.initialize`; the given state is in the aiding frame (no automatic alignment)."""
        super().initialize(t_ns, R_GI, p_IinG, v_IinG, bg, ba, P_imu)
        self._frame_given = True

    def _align(self) -> None:
        """Rotate (about z) and translate the whole state onto the requested initial pose, add the prior."""
        R_t, p_t, s_yaw, s_p = self._initial_pose
        imu = self.sm.imu
        Rz = rot_z(yaw_of(R_t @ imu.R.T))
        self.sm.change_frame(Rz, p_t - Rz @ imu.p, np.zeros(3), s_yaw, s_p)
        log.info("aligned the filter frame to the aiding frame (yaw %.2f deg, p %s)",
                 np.degrees(yaw_of(Rz)), np.round(p_t, 3))

    def apply_frame_alignment(self, R_z: Array, t: Array, sigma_yaw_rad: float, sigma_p: float,
                              pivot: Array | None = None) -> None:
        """Map the running filter from its own gauge into ``G``: ``p_G = R_z p + t``, ``R_GI = R_z R``
        (``R_z`` a rotation about z) for the whole state (``StateManager.change_frame``: IMU, clones, SLAM
        landmarks), and add the alignment's uncertainty: a yaw error ``sigma_yaw_rad`` about ``pivot`` (a point
        in ``G``, default the origin) and a translation error ``sigma_p`` per axis. The equivalent of
        :meth:`set_initial_pose` after initialisation (the automatic alignment uses it)."""
        if not self.initialized:
            raise EstimationError("apply_frame_alignment() needs an initialised filter")
        if sigma_yaw_rad < 0 or sigma_p < 0:
            raise ConfigError("prior standard deviations must not be negative")
        Rz = rot_z(yaw_of(np.asarray(R_z, dtype=float)))
        t = np.asarray(t, dtype=float).reshape(3)
        self.sm.change_frame(Rz, t, np.zeros(3) if pivot is None else np.asarray(pivot, dtype=float).reshape(3),
                             float(sigma_yaw_rad), float(sigma_p))
        if self._planar_z is not None and self.aiding.planar_height is None:
            self._planar_z += float(t[2])       # the height at initialisation, moved along
        self._path_s = None
        self._started = True
        self._frame_given = True
        self._last = self._estimate()
        log.info("aligned the running filter to the aiding frame (yaw %.2f deg ± %.2f, t %s ± %.3f m)",
                 np.degrees(yaw_of(Rz)), np.degrees(sigma_yaw_rad), np.round(t, 3), sigma_p)

    # ------------------------------------------------------------------------------------------
    def feed_aiding(self, m: PositionFix | RangeMeasurement) -> str:
        """A fix or a range (in arrival order): :meth:`feed_position_fix` or :meth:`feed_range`."""
        return self.feed_position_fix(m) if isinstance(m, PositionFix) else self.feed_range(m)

    def feed_position_fix(self, fix: PositionFix) -> str:
        """Queue a fix (in arrival order); returns its status now: ``used``, ``rejected``, ``pending``,
        ``too_old``, or ``buffered`` (for the automatic alignment)."""
        if fix.cov.shape != (3, 3) or fix.p_G.shape != (3,):
            raise EstimationError("a position fix needs p_G (3,) and cov (3,3)", t_ns=fix.t_ns)
        return self._feed(fix)

    def feed_range(self, meas: RangeMeasurement) -> str:
        """Queue a range (in arrival order); its anchor must be known. Returns its status now."""
        if int(meas.anchor_id) not in self.anchors:
            raise EstimationError(f"range to unknown anchor {meas.anchor_id}", t_ns=meas.t_ns)
        return self._feed(meas)

    @property
    def aligning(self) -> bool:
        """Whether the filter is still in its own gauge, waiting for the automatic alignment."""
        return self.aligner is not None and not self._frame_given

    def _feed(self, m: PositionFix | RangeMeasurement) -> str:
        if self.aligning:
            self.aligner.add(m)
            self.buffered += 1
            return "buffered"
        self._pending.append(m)
        if not self.initialized:
            return "pending"
        status = self._process_pending(only=m)
        if status != "pending":
            self._last = self._estimate()
        return status

    def feed_tracks(self, tracks: FrameTracks) -> Estimate | None:
        est = self._update(tracks)
        if est is not None and self.aligning:
            est = self._auto_align(int(tracks.t_ns), est)
        return est

    def _update(self, tracks: FrameTracks) -> Estimate | None:
        was = self.initialized
        t_before = self.sm.imu.t_ns if was else None
        est = super().feed_tracks(tracks)
        if not self.initialized or (was and self.sm.imu.t_ns == t_before):
            return est          # not initialised yet, or the frame was ignored (not after the previous one)
        if not self._started:       # first frame of the filter (static init, or after Estimator.initialize())
            if self._initial_pose is not None:
                self._align()
            self._started = True
        self._frames_since_init += 1
        changed = self._apply_constraints()
        if self._pending:
            self._process_pending()
            changed = True
        if changed or not was or self._frames_since_init == 1:
            self.sm.check(self.sm.imu.t_ns)
            self._last = self._estimate()
            return self._last
        return est

    def _auto_align(self, t_ns: int, est: Estimate) -> Estimate:
        """Feed the aligner this frame's pose; every 5 frames, once enough is buffered, try the fit and, when
        it is good, move the filter into ``G``. Returns the frame's estimate (in ``G`` after an alignment)."""
        if not np.all(np.isfinite(est.p_IinG)):
            return est
        if self._first_pose_ns is None:
            self._first_pose_ns = int(est.t_ns)
        self.aligner.add_estimate(est)
        self._frames_since_try += 1
        if self._frames_since_try < 5 or self.aligner.buffered < self.aiding.align_min_points:
            return est
        self._frames_since_try = 0
        fit = self.aligner.try_fit()
        if fit is None:
            return est
        self.apply_frame_alignment(fit.R_z, fit.t, fit.sigma_yaw_rad, fit.sigma_p, pivot=fit.pivot)
        self.alignment = fit = replace(fit, t_ns=t_ns)
        msg = (f"aiding frame: yaw {fit.yaw_deg:.2f} deg ± {np.degrees(fit.sigma_yaw_rad):.2f}, "
               f"t [{fit.t[0]:.2f}, {fit.t[1]:.2f}, {fit.t[2]:.2f}] m ± {fit.sigma_p:.2f} "
               f"from {fit.points} points ({fit.ranges} ranges), rms {fit.rms_m:.2f} m")
        self._aiding_events.append(FrameChange(t_ns, "aligned", msg, R=fit.R_z, t=fit.t,
                                               since_ns=self._first_pose_ns, details=fit.to_dict()))
        return self._last

    def take_events(self) -> list[Event]:
        """The back end's events since the last call, with the automatic alignments
        (:class:`vio.types.FrameChange`), oldest first."""
        out = super().take_events() + self._aiding_events
        self._aiding_events = []
        return sorted(out, key=lambda e: e.t_ns)

    def summary(self) -> dict:
        """:meth:`Estimator.summary` plus ``aiding`` (used / rejected / too_old per kind, and
        ``alignment: {buffered, alignments}``) and ``aiding_alignment`` (the fits), over filter resets."""
        tot = _Totals.of(self)
        out = super().summary()
        out["aiding"] = {**tot.stats, "alignment": {"buffered": tot.buffered, "alignments": len(tot.alignments)}}
        out["aiding_alignment"] = [a.to_dict() for a in tot.alignments]
        return out

    # ------------------------------------------------------------------------------------------
    def _process_pending(self, only: PositionFix | RangeMeasurement | None = None) -> str:
        """Apply what can be applied now; returns the status of ``only`` (or of the last one)."""
        sm = self.sm
        times = list(sm.clones)
        if not times:               # initialised through Estimator.initialize(), no frame yet
            return "pending"
        status = "pending"
        keep: list = []
        todo = [only] if only is not None else list(self._pending)
        for m in todo:
            kind = "fix" if isinstance(m, PositionFix) else "range"
            if self.aiding.timing == "arrival":
                t_use = times[-1]
            elif m.t_ns > times[-1]:
                keep.append(m)
                status = "pending"
                continue
            elif m.t_ns < times[0]:
                self.aiding_stats[kind]["too_old"] += 1
                self.decisions.append((kind, int(m.t_ns), "too_old"))
                status = "too_old"
                continue
            else:
                t_use = int(m.t_ns)
            ok = self._apply_fix(m, t_use) if kind == "fix" else self._apply_range(m, t_use)
            status = "used" if ok else "rejected"
            self.aiding_stats[kind][status] += 1
            self.decisions.append((kind, int(m.t_ns), status))
        if only is not None:
            if keep:
                return "pending"
            self._pending.remove(only)
            return status
        self._pending = keep
        return status

    def _pose_at(self, t_ns: int) -> tuple[list[Block], Array, Array, list[Array]]:
        """Blocks, interpolated ``R, p`` at ``t_ns`` and per-block 6x6 maps block error -> pose error."""
        clones = self.sm.clones
        if t_ns in clones:
            c = clones[t_ns]
            return [c], c.R, c.p, [np.eye(6)]
        times = np.fromiter(clones.keys(), dtype=np.int64)
        k = int(np.searchsorted(times, t_ns))
        c0, c1 = clones[int(times[k - 1])], clones[int(times[k])]
        s = (t_ns - c0.t_ns) / float(c1.t_ns - c0.t_ns)
        R, p, J0, J1 = interpolate_pose(c0.R, c0.p, c1.R, c1.p, s)
        M0 = np.zeros((6, 6))
        M1 = np.zeros((6, 6))
        M0[0:3, 0:3], M0[3:6, 3:6] = J0, (1.0 - s) * np.eye(3)
        M1[0:3, 0:3], M1[3:6, 3:6] = J1, s * np.eye(3)
        return [c0, c1], R, p, [M0, M1]

    def _gated_update(self, kind: str, blocks: list[Block], H: Array, r: Array, R: Array, gate: bool,
                      t_ns: int) -> bool:
        sm = self.sm
        S = H @ sm.cov(blocks) @ H.T + R
        try:
            nis = float(r @ np.linalg.solve(S, r))
        except np.linalg.LinAlgError as e:
            raise EstimationError(f"{kind}: singular innovation covariance", t_ns=t_ns) from e
        if gate and nis > chi2_gate(self.aiding.gate_prob, r.shape[0]):
            return False
        self.nis[kind].append(nis)
        sm.update(blocks, H, r, R, t_ns=t_ns)
        return True

    def _apply_fix(self, fix: PositionFix, t_ns: int) -> bool:
        blocks, R, p, M = self._pose_at(t_ns)
        h, H_th, H_p = antenna_model(R, p, self._gnss_lever)
        H = np.hstack([np.hstack([H_th, H_p]) @ Mb for Mb in M])
        return self._gated_update("fix", blocks, H, fix.p_G - h, fix.cov * self.aiding.gnss_cov_inflation,
                                  self.aiding.gating, fix.t_ns)

    def _apply_range(self, m: RangeMeasurement, t_ns: int) -> bool:
        blocks, R, p, M = self._pose_at(t_ns)
        h, H_th, H_p = range_model(R, p, self._uwb_lever, self.anchors[int(m.anchor_id)])
        H = np.hstack([np.hstack([H_th, H_p]) @ Mb for Mb in M])
        sig = m.sigma_m * self.aiding.range_sigma_inflation
        return self._gated_update("range", blocks, H, np.array([m.range_m - h]), np.array([[sig * sig]]),
                                  self.aiding.gating, m.t_ns)

    # ------------------------------------------------------------------------------------------
    def _apply_constraints(self) -> bool:
        a = self.aiding
        if not (a.nonholonomic or a.planar or self.path is not None):
            return False
        if (self._frames_since_init - 1) % a.constraint_every:
            return False
        sm = self.sm
        imu = sm.imu
        t = imu.t_ns
        gate = a.constraint_gating
        done = False
        if a.nonholonomic:
            h, H_th, H_v = body_velocity_model(imu.R, imu.v, self.R_IV)
            H = np.zeros((2, 15))
            H[:, ImuState.TH] = H_th[1:3]
            H[:, ImuState.V] = H_v[1:3]
            ok = self._gated_update("nhc", [imu], H, -h[1:3], np.eye(2) * a.nhc_sigma ** 2, gate, t)
            self.aiding_stats["nhc"]["used" if ok else "rejected"] += 1
            done = True
        if a.planar:
            if self._planar_z is None:
                self._planar_z = float(imu.p[2])
            H = np.zeros((1, 15))
            H[0, 5] = 1.0
            ok = self._gated_update("planar", [imu], H, np.array([self._planar_z - imu.p[2]]),
                                    np.array([[a.planar_sigma ** 2]]), gate, t)
            self.aiding_stats["planar"]["used" if ok else "rejected"] += 1
            done = True
        if self.path is not None:
            h, N, s = self.path.residual(imu.p, self._path_s, a.path_window_m if self._path_s is not None else np.inf)
            H = np.zeros((2, 15))
            H[:, ImuState.P] = N
            ok = self._gated_update("path", [imu], H, -h, np.eye(2) * a.path_sigma ** 2, gate, t)
            self.aiding_stats["path"]["used" if ok else "rejected"] += 1
            if ok:
                self._path_s = self.path.closest(imu.p, s, a.path_window_m)[3]
            done = True
        return done

    # ------------------------------------------------------------------------------------------
    @property
    def pending(self) -> int:
        """Measurements waiting for a clone at or after their time."""
        return len(self._pending)

    def stats_summary(self) -> dict[str, dict[str, int]]:
        """This filter's counts per kind (``fix``, ``range``, ``nhc``, ...): used / rejected / too_old."""
        return {k: dict(v) for k, v in self.aiding_stats.items() if v}


@dataclass(frozen=True)
class _Totals:
    """The aiding counts and alignments of an estimator and of those it replaced (filter resets)."""

    stats: dict[str, dict[str, int]]
    buffered: int
    alignments: list[FrameFit]

    @classmethod
    def of(cls, est: AidedEstimator | None) -> _Totals:
        if est is None:
            return cls({}, 0, [])
        prev = est._carried
        stats = {k: dict(v) for k, v in prev.stats.items()}
        for k, v in est.stats_summary().items():
            d = stats.setdefault(k, {})
            for s, n in v.items():
                d[s] = d.get(s, 0) + int(n)
        own = [est.alignment] if est.alignment is not None else []
        return cls(stats, prev.buffered + est.buffered, prev.alignments + own)


# ----------------------------------------------------------------------------------------------
# automatic frame alignment (no ground truth): the filter's gauge -> the aiding frame G
@dataclass(frozen=True)
class FrameFit:
    """``p_G = R_z (p - x̄) + c`` fitted from buffered aiding measurements and the filter's own poses."""

    R_z: Array               # rotation about z (3x3)
    t: Array                 # translation: p_G = R_z p + t  (t = c - R_z x̄)
    pivot: Array             # c, the centre of the fitted points in G (the yaw error is about it)
    sigma_yaw_rad: float     # prior standard deviations handed to the filter (already scaled)
    sigma_p: float
    rms_m: float             # RMS of the fit's residuals (fix: |error| m, range: m)
    points: int              # fixes / trilaterated positions used
    ranges: int              # ranges used in the refinement
    rejected: int            # measurements dropped as outliers by the fit
    path_m: float            # filter path length spanned by the points
    spread_m: float          # horizontal extent of the points
    t_ns: int = 0            # when the alignment was applied (filled by the caller)

    @property
    def yaw_deg(self) -> float:
        return float(np.degrees(yaw_of(self.R_z)))

    def to_dict(self) -> dict:
        return {"yaw_deg": self.yaw_deg, "t": [float(v) for v in self.t], "pivot": [float(v) for v in self.pivot],
                "sigma_yaw_deg": float(np.degrees(self.sigma_yaw_rad)), "sigma_p_m": float(self.sigma_p),
                "rms_m": float(self.rms_m), "points": int(self.points), "ranges": int(self.ranges),
                "rejected": int(self.rejected), "path_m": float(self.path_m), "spread_m": float(self.spread_m),
                "t_ns": int(self.t_ns)}


class FrameAligner:
    """Finds the yaw + translation that maps the filter's gauge onto the aiding frame ``G``, without ground truth.

    Feed it the filter's per-frame estimates (:meth:`add_estimate`, in its own gauge) and the aiding
    measurements that arrive before the alignment (:meth:`add`); :meth:`try_fit` returns a
    :class:`FrameFit` once the buffered data determine the frame well enough, else ``None``:

    1. points: each fix ``y = p_A`` paired with the filter's antenna position ``x = p + R l`` at the fix time
       (positions interpolated between frames); ranges binned into windows of ``align_range_window_s`` with
       ≥ 3 distinct anchors give a :func:`trilaterate` d position (paired with the tag position at the bin's
       mean time);
    2. closed-form yaw + translation (:func:`vio.geometry.align_posyaw`), with points whose residual exceeds
       3x the robust (median) residual — and at least 1 m — dropped, twice;
    3. Gauss-Newton on the raw measurements (fixes weighted by their covariance, ranges by their sigma),
       parameters ``(ψ, c)`` of ``p_G = R_z(ψ) (x - x̄) + c``; measurements outside the 99.9 % χ² gate are
       dropped; the parameter covariance ``(JᵀWJ)⁻¹`` scaled by ``max(1, χ²/dof)`` gives the sigmas,
       multiplied by ``align_sigma_scale`` (the filter's own drift over the buffer is not in the model).

    Ready when the points span ``align_min_path_m`` of filter path, number ≥ ``align_min_points``, extend
    ``align_min_spread_m`` horizontally, and the yaw sigma is ≤ ``align_max_sigma_yaw_deg``.
    """

    def __init__(self, config: AidingConfig | None = None, anchors: dict[int, Array] | None = None,
                 offset_ns: int = 0) -> None:
        self.cfg = config or AidingConfig()
        self.anchors = {int(k): np.asarray(v, dtype=float).reshape(3) for k, v in (anchors or {}).items()}
        self.offset_ns = int(offset_ns)        # IMU clock = camera clock + offset (estimates are camera time)
        self._gl = np.asarray(self.cfg.gnss_lever_arm, dtype=float)
        self._ul = np.asarray(self.cfg.uwb_lever_arm, dtype=float)
        self._t: list[int] = []
        self._p: list[Array] = []
        self._R: list[Array] = []
        self.fixes: list[PositionFix] = []
        self.ranges: list[RangeMeasurement] = []
        self.last_reason = "no data"

    def add_estimate(self, est: Estimate) -> None:
        t = int(est.t_ns) + self.offset_ns
        if self._t and t <= self._t[-1]:
            return
        from vio.geometry import quat_to_rot

        self._t.append(t)
        self._p.append(np.asarray(est.p_IinG, dtype=float).copy())
        self._R.append(quat_to_rot(np.asarray(est.quat_xyzw, dtype=float)))

    def add(self, m: PositionFix | RangeMeasurement) -> None:
        (self.fixes if isinstance(m, PositionFix) else self.ranges).append(m)

    @property
    def buffered(self) -> int:
        return len(self.fixes) + len(self.ranges)

    # -- the filter's trajectory at a time -------------------------------------------------------------
    def _tag(self, t_ns: int, lever: Array) -> Array | None:
        ts = self._t
        if len(ts) < 2 or t_ns < ts[0] or t_ns > ts[-1]:
            return None
        k = int(np.searchsorted(np.asarray(ts), t_ns))
        k = min(max(k, 1), len(ts) - 1)
        s = (t_ns - ts[k - 1]) / float(ts[k] - ts[k - 1])
        p = (1.0 - s) * self._p[k - 1] + s * self._p[k]
        R = self._R[k - 1] if s < 0.5 else self._R[k]
        return p + R @ lever

    def _prune(self) -> None:
        if not self._t:
            return
        t_min = self._t[-1] - int(self.cfg.align_max_buffer_s * 1e9)
        self.fixes = [f for f in self.fixes if f.t_ns >= t_min]
        self.ranges = [r for r in self.ranges if r.t_ns >= t_min]
        while len(self._t) > 2 and self._t[1] < t_min - int(1e9):
            del self._t[0], self._p[0], self._R[0]

    # -- the fit ------------------------------------------------------------------------------------
    def _points(self) -> tuple[list[Array], list[Array], list[int]]:
        xs, ys, ts = [], [], []
        for f in self.fixes:
            x = self._tag(f.t_ns, self._gl)
            if x is not None:
                xs.append(x)
                ys.append(np.asarray(f.p_G, dtype=float))
                ts.append(int(f.t_ns))
        if self.ranges and len(self.anchors) >= 3:
            w = int(self.cfg.align_range_window_s * 1e9)
            rs = sorted(self.ranges, key=lambda r: r.t_ns)
            t0 = rs[0].t_ns
            bins: dict[int, list[RangeMeasurement]] = {}
            for r in rs:
                bins.setdefault((r.t_ns - t0) // w, []).append(r)
            x0 = None
            for group in bins.values():
                per: dict[int, list[float]] = {}
                for r in group:
                    per.setdefault(int(r.anchor_id), []).append(float(r.range_m))
                if len(per) < 3:
                    continue
                tm = int(np.mean([r.t_ns for r in group]))
                x = self._tag(tm, self._ul)
                if x is None:
                    continue
                ids = sorted(per)
                try:
                    y = trilaterate(np.stack([self.anchors[i] for i in ids]), [np.median(per[i]) for i in ids], x0)
                except (EstimationError, np.linalg.LinAlgError):
                    continue
                if not np.all(np.isfinite(y)):
                    continue
                x0 = y
                xs.append(x)
                ys.append(y)
                ts.append(tm)
        return xs, ys, ts

    def try_fit(self) -> FrameFit | None:
        """A fit when the buffered data suffice (see the class docstring), else ``None`` (``last_reason``)."""
        cfg = self.cfg
        self._prune()
        xs, ys, ts = self._points()
        if len(xs) < cfg.align_min_points:
            self.last_reason = f"{len(xs)} of {cfg.align_min_points} points"
            return None
        X, Y = np.array(xs), np.array(ys)
        keep = np.ones(len(X), dtype=bool)
        try:
            for _ in range(3):
                R, t, _s = align_posyaw(X[keep], Y[keep])
                res = np.linalg.norm(Y - (X @ R.T + t), axis=1)
                thr = max(3.0 * float(np.median(res[keep])), 1.0)
                new = res <= thr
                if new.sum() < cfg.align_min_points or np.array_equal(new, keep):
                    break
                keep = new
        except AlignmentError as e:
            self.last_reason = str(e)
            return None
        if keep.sum() < cfg.align_min_points:
            self.last_reason = "too many outliers among the points"
            return None
        Xk, tk = X[keep], np.asarray(ts)[keep]
        spread = float(np.linalg.norm(np.ptp(Xk[:, :2], axis=0)))
        ti = np.asarray(self._t)
        sel = (ti >= tk.min()) & (ti <= tk.max())
        P = np.asarray(self._p)[sel]
        path = float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1))) if P.shape[0] > 1 else 0.0
        if path < cfg.align_min_path_m or spread < cfg.align_min_spread_m:
            self.last_reason = f"path {path:.1f} m, spread {spread:.1f} m"
            return None
        xbar = Xk.mean(axis=0)
        yaw = yaw_of(R)
        c = R @ xbar + t
        out = self._refine(yaw, c, xbar)
        if out is None:
            self.last_reason = "refinement failed"
            return None
        yaw, c, C, rms, n_fix, n_rng, n_rej = out
        sy = cfg.align_sigma_scale * float(np.sqrt(C[0, 0]))
        sp = cfg.align_sigma_scale * float(np.sqrt(np.max(np.linalg.eigvalsh(C[1:4, 1:4]))))
        if np.degrees(sy) > cfg.align_max_sigma_yaw_deg:
            self.last_reason = f"yaw sigma {np.degrees(sy):.1f} deg"
            return None
        Rz = rot_z(yaw)
        self.last_reason = "aligned"
        return FrameFit(Rz, c - Rz @ xbar, c, sy, sp, rms, int(keep.sum()), n_rng, n_rej + int((~keep).sum()),
                        path, spread)

    def _refine(self, yaw: float, c: Array, xbar: Array):
        """Gauss-Newton on the raw fixes and ranges; returns yaw, c, covariance (4x4), rms, counts."""
        rows = []           # (kind, x (3,), z, W^(1/2), anchor)
        for f in self.fixes:
            x = self._tag(f.t_ns, self._gl)
            if x is not None:
                L = np.linalg.cholesky(np.linalg.inv(np.asarray(f.cov, dtype=float)))
                rows.append(("fix", x - xbar, np.asarray(f.p_G, dtype=float), L.T, None))
        for r in self.ranges:
            a = self.anchors.get(int(r.anchor_id))
            x = self._tag(r.t_ns, self._ul)
            if a is not None and x is not None:
                rows.append(("range", x - xbar, float(r.range_m), np.array([[1.0 / r.sigma_m]]), a))
        if not rows:
            return None
        use = np.ones(len(rows), dtype=bool)
        theta = np.r_[yaw, c]
        for it in range(12):
            Rz = rot_z(theta[0])
            dR = np.array([[-np.sin(theta[0]), -np.cos(theta[0]), 0.0], [np.cos(theta[0]), -np.sin(theta[0]), 0.0],
                           [0.0, 0.0, 0.0]])
            Js, rs, d2, pos = [], [], np.zeros(len(rows)), []
            for k, (kind, x, z, Wh, a) in enumerate(rows):
                q = Rz @ x + theta[1:4]
                Jq = np.column_stack([dR @ x, np.eye(3)])
                if kind == "fix":
                    rr, J = z - q, Jq
                    pos.append(float(np.linalg.norm(rr)))
                else:
                    d = q - a
                    n = max(float(np.linalg.norm(d)), 1e-9)
                    rr, J = np.array([z - n]), (d / n)[None, :] @ Jq
                rw, Jw = Wh @ rr, Wh @ J
                d2[k] = float(rw @ rw)
                if use[k]:
                    Js.append(Jw)
                    rs.append(rw)
            J = np.vstack(Js)
            r = np.concatenate(rs)
            H = J.T @ J
            try:
                step = np.linalg.solve(H, J.T @ r)
            except np.linalg.LinAlgError:
                return None
            theta = theta + step
            if it >= 2:         # gate once the solution has settled
                dof = np.array([3 if row[0] == "fix" else 1 for row in rows])
                gate = np.array([chi2_gate(0.999, int(q)) for q in dof])
                new = d2 <= gate
                if new.sum() >= 4 and not np.array_equal(new, use):
                    use = new
                    continue
            if np.linalg.norm(step) < 1e-8:
                break
        chi = float(np.sum(d2[use]))
        dof_all = sum(3 if rows[k][0] == "fix" else 1 for k in range(len(rows)) if use[k])
        C = np.linalg.inv(H) * max(1.0, chi / max(dof_all - 4, 1))
        Rz = rot_z(theta[0])
        res = []
        for k, (kind, x, z, _Wh, a) in enumerate(rows):
            if not use[k]:
                continue
            q = Rz @ x + theta[1:4]
            res.append(np.linalg.norm(z - q) if kind == "fix" else abs(z - np.linalg.norm(q - a)))
        rms = float(np.sqrt(np.mean(np.square(res)))) if res else 0.0
        n_fix = sum(1 for k in range(len(rows)) if use[k] and rows[k][0] == "fix")
        n_rng = sum(1 for k in range(len(rows)) if use[k] and rows[k][0] == "range")
        return float(theta[0]), theta[1:4].copy(), C, rms, n_fix, n_rng, int((~use).sum())
