"""Online adaptation of the IMU and pixel noise from the filter's own innovations (covariance matching).

Every MSCKF feature update gives, after the null-space projection and whitening by the assumed measurement
noise ``R`` (so that ``R = I``), a residual ``r`` (``d`` rows) and its predicted covariance
``S = H P Hᵀ + I``. When the filter's noise model is right, ``E[rᵀr] = tr(H P Hᵀ) + d``. When the state
covariance is ``α`` times too small (IMU noise too low) and the measurement noise ``β`` times too small
(pixel noise too low), ``E[rᵀr] = α tr(H P Hᵀ) + β d`` (Mehra's covariance matching). Over the features of
the last ``adapt_frames`` frames — all triangulated ones, before the χ² gate, which would otherwise cut the
evidence of a too-small covariance away — ``(α, β)`` are the least-squares fit of that line, made robust by
iteratively down-weighting features whose ``rᵀr`` is far beyond what the fit predicts (outlier tracks). Each
step then multiplies the IMU noise densities (white noise and random walks) by ``α^gain`` and the pixel
noise variance by ``β^gain``, within ``[min_scale, max_scale]`` of the values at initialisation (the
calibration's, or those read off the still window): a slow, bounded controller, not a per-frame estimate.

The two columns of the fit are far from collinear in practice: ``tr(H P Hᵀ) / d`` varies by orders of
magnitude between short and long tracks and between far and near features.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from backend.config import NoiseConfig

log = logging.getLogger(__name__)
Array = NDArray[np.float64]


@dataclass(frozen=True)
class MatchResult:
    """The fit of :func:`match_covariance`: the scales, their standard errors, the features that carried weight."""

    alpha: float
    beta: float
    se_alpha: float
    se_beta: float
    n: int

    @property
    def ok(self) -> bool:
        return self.n > 0


def match_covariance(rtr: Array, hph: Array, dof: Array, iterations: int = 5, cut: float = 4.0) -> MatchResult:
    """Fit ``rtr ≈ α·hph + β·dof`` (per feature: squared whitened residual, ``tr(H P Hᵀ)`` whitened, rows)
    with ``α, β ≥ 0`` by least squares, each feature weighted by the inverse of its predicted variance
    (``2 (α hph + β d)²/d`` for a χ²-like spread), iterated with features more than ``cut`` of the widest
    possible standard deviations (``√2 ·`` prediction) above the fit given zero weight (outlier tracks).
    The standard errors come from the weighted normal matrix: where ``tr(H P Hᵀ)`` is small against the
    measurement noise (a well-tracked state), ``α`` is barely determined and its error says so."""
    none = MatchResult(float("nan"), float("nan"), float("inf"), float("inf"), 0)
    rtr, hph, dof = (np.asarray(v, dtype=float).reshape(-1) for v in (rtr, hph, dof))
    ok = np.isfinite(rtr) & np.isfinite(hph) & (dof > 0) & (hph >= 0)
    rtr, hph, dof = rtr[ok], hph[ok], dof[ok]
    if rtr.size < 10:
        return none
    # first a fit without the outlier cut (weights from the assumed model), then reweighted fits that cut
    a, b = _fit(rtr, hph, dof, 1.0 / np.maximum(hph + dof, 1e-12) ** 2 * dof)
    w = np.ones_like(rtr)
    for _ in range(iterations):
        pred = np.maximum(a * hph + b * dof, 1e-12)
        # weight: the spread of a χ²_d-like variable; cut: the widest spread the sum can have (one dominant
        # eigenvalue of S, χ²_1-like), so that skewed but valid features are not cut
        w = (rtr - pred <= cut * np.sqrt(2.0) * pred) * dof / (2.0 * pred ** 2)
        if np.count_nonzero(w) < 10:
            return none
        a, b = _fit(rtr, hph, dof, w)
    A = np.stack([hph, dof], axis=1)
    N = A.T @ (A * w[:, None])
    try:
        C = np.linalg.inv(N)
        se_a, se_b = float(np.sqrt(max(C[0, 0], 0.0))), float(np.sqrt(max(C[1, 1], 0.0)))
    except np.linalg.LinAlgError:
        se_a = se_b = float("inf")
    return MatchResult(a, b, se_a, se_b, int(np.count_nonzero(w)))


def match_measurement_noise(rtr: Array, hph: Array, dof: Array, iterations: int = 5, cut: float = 4.0
                            ) -> MatchResult:
    """The fit of :func:`match_covariance` with ``α = 1`` held: ``rtr − hph ≈ β·dof`` (robust, weighted)."""
    rtr, hph, dof = (np.asarray(v, dtype=float).reshape(-1) for v in (rtr, hph, dof))
    ok = np.isfinite(rtr) & np.isfinite(hph) & (dof > 0) & (hph >= 0)
    rtr, hph, dof = rtr[ok], hph[ok], dof[ok]
    if rtr.size < 10:
        return MatchResult(float("nan"), float("nan"), float("inf"), float("inf"), 0)
    b = max(float(np.median((rtr - hph) / dof)), 1e-6)
    for _ in range(iterations):
        pred = hph + b * dof
        w = (rtr - pred <= cut * np.sqrt(2.0) * pred) * dof / (2.0 * pred ** 2)
        if np.count_nonzero(w) < 10:
            return MatchResult(float("nan"), float("nan"), float("inf"), float("inf"), 0)
        b = max(float(np.sum(w * dof * (rtr - hph)) / np.sum(w * dof * dof)), 1e-6)
    return MatchResult(1.0, b, 0.0, float(1.0 / np.sqrt(np.sum(w * dof * dof))), int(np.count_nonzero(w)))


def _fit(rtr: Array, hph: Array, dof: Array, w: Array) -> tuple[float, float]:
    """Weighted least squares of ``rtr ≈ α hph + β dof`` with ``α, β ≥ 0``."""
    sw = np.sqrt(w)
    A = np.stack([hph, dof], axis=1) * sw[:, None]
    y = rtr * sw
    sol, *_ = np.linalg.lstsq(A, y, rcond=None)
    if sol[0] >= 0 and sol[1] >= 0:
        return float(sol[0]), float(sol[1])
    # on the boundary: the better of the two one-term fits
    best = None
    for col in (0, 1):
        c = float(max((A[:, col] @ y) / max(A[:, col] @ A[:, col], 1e-300), 0.0))
        cost = float(np.sum((y - c * A[:, col]) ** 2))
        if best is None or cost < best[0]:
            best = (cost, col, c)
    _, col, c = best
    return (c, 0.0) if col == 0 else (0.0, c)


def _significant_log(x: float, se: float, k: float = 2.0) -> float:
    """``log x`` shrunk towards 0 by ``k`` standard errors (0 when ``x`` is within ``k·se`` of 1)."""
    if not (x > 0 and np.isfinite(se)):
        return 0.0
    lo, hi = max(x - k * se, 1e-9), x + k * se
    if lo <= 1.0 <= hi:
        return 0.0
    return float(np.log(lo) if lo > 1.0 else np.log(hi))


@dataclass
class NoiseAdapter:
    """The online controller of the module docstring; one per estimator."""

    config: NoiseConfig
    #: current multipliers of the IMU noise densities and of the pixel noise variance
    imu_scale: float = 1.0
    pixel_var_scale: float = 1.0
    history: list[tuple[int, float, float, float, float]] = field(default_factory=list)  # t, α, β, scales
    _buf: list[tuple[Array, Array, Array]] = field(default_factory=list)
    _frames: int = 0

    def add(self, rtr: Array, hph: Array, dof: Array) -> None:
        """The innovation terms of one frame's features (see :func:`match_covariance`)."""
        if len(rtr):
            self._buf.append((np.asarray(rtr, float), np.asarray(hph, float), np.asarray(dof, float)))

    def end_frame(self, t_ns: int) -> bool:
        """Count a frame; every ``adapt_frames`` frames fit and adapt. True when the scales changed."""
        self._frames += 1
        c = self.config
        if c.adapt == "none" or self._frames < c.adapt_frames:
            return False
        self._frames = 0
        if not self._buf:
            return False
        rtr, hph, dof = (np.concatenate(x) for x in zip(*self._buf))
        self._buf.clear()
        m = match_covariance(rtr, hph, dof)
        if not m.ok:
            return False
        lo, hi = c.min_scale, c.max_scale
        # The state term is identifiable only where it is a visible part of the innovations and the fit pins it
        # down; otherwise (a well-tracked state: tr(H P Hᵀ) ≪ d) only the total is, and it is given to the
        # measurement noise with α = 1.
        separable = (np.sum(hph) >= c.min_state_share * np.sum(dof) and m.se_alpha < 0.2 * max(m.alpha, 1e-9))
        if not separable:
            m = match_measurement_noise(rtr, hph, dof)
        # move only by what the data show: the part of log α (log β) beyond two standard errors
        step_a = _significant_log(m.alpha, m.se_alpha) if separable else 0.0
        step_b = _significant_log(m.beta, m.se_beta)
        self.imu_scale = float(np.clip(self.imu_scale * np.exp(0.5 * c.adapt_gain * step_a), lo, hi))
        self.pixel_var_scale = float(np.clip(self.pixel_var_scale * np.exp(c.adapt_gain * step_b), lo ** 2, hi ** 2))
        self.history.append((int(t_ns), m.alpha, m.beta, self.imu_scale, self.pixel_var_scale))
        log.debug("noise adaptation at t=%.3f s: alpha %.2f ± %.2f, beta %.2f ± %.2f over %d features -> IMU x%.2f, "
                  "pixel var x%.2f", t_ns * 1e-9, m.alpha, m.se_alpha, m.beta, m.se_beta, m.n, self.imu_scale,
                  self.pixel_var_scale)
        return True
