"""Reusable Kalman filter and extended Kalman filter, written as in the lecture (sections 5-6).

Prediction (marginalisation of a joint Gaussian): for ``x_{k+1} = A x_k + B u_k + q_k``, ``q ~ N(0, Q)``,
the pair ``(x_k, x_{k+1})`` is jointly Gaussian with mean ``[x̂; A x̂ + B u]`` and covariance
``[[P, P Aᵀ], [A P, A P Aᵀ + Q]]``; its ``x_{k+1}`` marginal gives ``x̂ <- A x̂ + B u``, ``P <- A P Aᵀ + Q``.

Update (conditioning): for ``z = H x + r``, ``r ~ N(0, R)``, the pair ``(x, z)`` is jointly Gaussian with
mean ``[x̂; H x̂]`` and covariance ``[[P, P Hᵀ], [H P, S]]``, ``S = H P Hᵀ + R``. Conditioning on the measured
``z`` gives the gain ``K = P Hᵀ S⁻¹``, ``x̂ <- x̂ + K (z - H x̂)`` and ``P <- P - K H P`` (or the Joseph form
``(I - K H) P (I - K H)ᵀ + K R Kᵀ``, symmetric and positive for any gain).

Consistency: innovation ``y = z - H x̂`` (``z - h(x̂)`` for the EKF) with covariance ``S``;
NIS ``yᵀ S⁻¹ y ~ χ²(dim z)``; NEES ``eᵀ P⁻¹ e ~ χ²(dim x)``; a measurement whose Mahalanobis distance
exceeds the χ² quantile of the gate is rejected.

EKF: ``x_{k+1} = f(x_k, u_k) + q_k``, ``z = h(x) + r``, linearised at the operating point:
``A_k = ∂f/∂x |(x̂_k, u_k)``, ``H_k = ∂h/∂x |x̂_k``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vio.errors import EstimationError, VioError

log = logging.getLogger(__name__)

Array = NDArray[np.float64]


# ----------------------------------------------------------------------------------------------
# Gaussian building blocks
# ----------------------------------------------------------------------------------------------
def gaussian_marginal(mean: ArrayLike, cov: ArrayLike, keep: ArrayLike) -> tuple[Array, Array]:
    """Marginal of a joint Gaussian over the indices ``keep``."""
    mean = np.asarray(mean, dtype=float)
    cov = np.asarray(cov, dtype=float)
    keep = np.asarray(keep)
    return mean[keep], cov[np.ix_(keep, keep)]


def gaussian_condition(mean: ArrayLike, cov: ArrayLike, observed: ArrayLike, value: ArrayLike
                       ) -> tuple[Array, Array]:
    """Distribution of the unobserved part of a joint Gaussian given ``x[observed] = value``.

    ``μ_a|b = μ_a + Σ_ab Σ_bb⁻¹ (b - μ_b)``, ``Σ_a|b = Σ_aa - Σ_ab Σ_bb⁻¹ Σ_ba``.
    """
    mean = np.asarray(mean, dtype=float)
    cov = np.asarray(cov, dtype=float)
    b = np.zeros(mean.size, dtype=bool)
    b[np.asarray(observed)] = True
    a = ~b
    S_ab, S_bb = cov[np.ix_(a, b)], cov[np.ix_(b, b)]
    G = np.linalg.solve(S_bb, S_ab.T).T                    # Σ_ab Σ_bb⁻¹
    mu = mean[a] + G @ (np.asarray(value, dtype=float) - mean[b])
    return mu, cov[np.ix_(a, a)] - G @ S_ab.T


def mahalanobis2(y: ArrayLike, S: ArrayLike) -> float:
    """Squared Mahalanobis distance ``yᵀ S⁻¹ y``."""
    y = np.asarray(y, dtype=float).reshape(-1)
    return float(y @ np.linalg.solve(np.asarray(S, dtype=float), y))


def nees(x_true: ArrayLike, x_est: ArrayLike, P: ArrayLike) -> float:
    """Normalised estimation error squared ``eᵀ P⁻¹ e``, ``e = x_true - x_est``."""
    return mahalanobis2(np.asarray(x_true, dtype=float) - np.asarray(x_est, dtype=float), P)


def chi2_threshold(dof: int, prob: float = 0.95) -> float:
    """The ``prob`` quantile of χ²(``dof``)."""
    from scipy.stats import chi2

    return float(chi2.ppf(prob, dof))


def chi2_band(dof: int, runs: int = 1, prob: float = 0.95) -> tuple[float, float]:
    """Two-sided ``prob`` band of the mean of ``runs`` independent χ²(``dof``) values
    (``χ²⁻¹((1∓prob)/2, runs dof) / runs``): the NEES/NIS consistency test over Monte Carlo runs."""
    from scipy.stats import chi2

    lo, hi = chi2.ppf([(1 - prob) / 2, (1 + prob) / 2], runs * dof) / runs
    return float(lo), float(hi)


@dataclass(frozen=True)
class UpdateResult:
    """What an update saw: innovation ``y``, its covariance ``S``, ``nis = yᵀ S⁻¹ y``, the gain and whether
    the measurement passed the gate (``accepted``; a rejected one leaves the state unchanged)."""

    innovation: Array
    S: Array
    nis: float
    accepted: bool
    gain: Array | None


# ----------------------------------------------------------------------------------------------
# filters
# ----------------------------------------------------------------------------------------------
class KalmanFilter:
    """Linear Gaussian Kalman filter holding ``x`` (n,) and ``P`` (n, n).

    ``gate`` (probability, e.g. 0.99, or None) sets the default Mahalanobis gate of :meth:`update`.
    ``joseph`` selects the Joseph-form covariance update by default.
    """

    def __init__(self, x0: ArrayLike, P0: ArrayLike, *, joseph: bool = False, gate: float | None = None) -> None:
        self.x = np.asarray(x0, dtype=float).reshape(-1).copy()
        self.P = np.asarray(P0, dtype=float).reshape(self.x.size, self.x.size).copy()
        self.joseph = joseph
        self.gate = gate
        tol = 1e-12 * max(1.0, float(np.max(np.abs(self.P))) if self.P.size else 1.0)
        if not np.allclose(self.P, self.P.T) or np.any(np.linalg.eigvalsh(self.P) < -tol):
            raise VioError("P0 must be symmetric positive semi-definite")

    @property
    def dim(self) -> int:
        return int(self.x.size)

    # -- prediction ---------------------------------------------------------------------------
    def predict(self, A: ArrayLike, Q: ArrayLike, B: ArrayLike | None = None, u: ArrayLike | None = None) -> None:
        """``x̂ <- A x̂ + B u``, ``P <- A P Aᵀ + Q`` (the ``x_{k+1}`` marginal of the joint Gaussian)."""
        A = np.asarray(A, dtype=float)
        mean = A @ self.x
        if B is not None and u is not None:
            mean = mean + np.asarray(B, dtype=float) @ np.asarray(u, dtype=float)
        self._set_predicted(mean, A, Q)

    def _set_predicted(self, mean: Array, A: Array, Q: ArrayLike) -> None:
        self.x = mean
        P = A @ self.P @ A.T + np.asarray(Q, dtype=float)
        self.P = 0.5 * (P + P.T)

    def joint_prediction(self, A: ArrayLike, Q: ArrayLike) -> tuple[Array, Array]:
        """The joint Gaussian of ``(x_k, x_{k+1})`` (mean ``2n``, covariance ``2n x 2n``) — for teaching/tests."""
        A = np.asarray(A, dtype=float)
        PA = self.P @ A.T
        mean = np.concatenate([self.x, A @ self.x])
        cov = np.block([[self.P, PA], [PA.T, A @ PA + np.asarray(Q, dtype=float)]])
        return mean, cov

    # -- update -------------------------------------------------------------------------------
    def innovation(self, z: ArrayLike, H: ArrayLike, R: ArrayLike) -> tuple[Array, Array]:
        """``y = z - H x̂`` and ``S = H P Hᵀ + R``."""
        H = np.atleast_2d(np.asarray(H, dtype=float))
        return np.asarray(z, dtype=float).reshape(-1) - H @ self.x, H @ self.P @ H.T + np.asarray(R, dtype=float)

    def update(self, z: ArrayLike, H: ArrayLike, R: ArrayLike, *, joseph: bool | None = None,
               gate: float | None | str = "default") -> UpdateResult:
        """Condition on ``z = H x + r``. Returns the :class:`UpdateResult` (innovation, S, NIS, accepted)."""
        H = np.atleast_2d(np.asarray(H, dtype=float))
        y, S = self.innovation(z, H, R)
        return self._apply(y, S, H, np.asarray(R, dtype=float), joseph, gate)

    def _apply(self, y: Array, S: Array, H: Array, R: Array, joseph: bool | None, gate: float | None | str
               ) -> UpdateResult:
        gate = self.gate if gate == "default" else gate
        joseph = self.joseph if joseph is None else joseph
        try:
            nis = mahalanobis2(y, S)
        except np.linalg.LinAlgError:
            raise EstimationError("innovation covariance S is singular") from None
        if gate is not None and nis > chi2_threshold(y.size, float(gate)):
            log.debug("measurement rejected by the %.3g gate: NIS %.3g", gate, nis)
            return UpdateResult(y, S, nis, False, None)
        K = np.linalg.solve(S, H @ self.P).T                  # P Hᵀ S⁻¹ (S and P symmetric)
        self.x = self.x + K @ y
        if joseph:
            IKH = np.eye(self.dim) - K @ H
            P = IKH @ self.P @ IKH.T + K @ R @ K.T
        else:
            P = self.P - K @ H @ self.P
        self.P = 0.5 * (P + P.T)
        return UpdateResult(y, S, nis, True, K)

    def nees(self, x_true: ArrayLike) -> float:
        """NEES of the current estimate against ``x_true``."""
        return nees(x_true, self.x, self.P)


class ExtendedKalmanFilter(KalmanFilter):
    """EKF: non-linear ``f`` and ``h`` with their Jacobians evaluated at the current estimate."""

    def predict_nonlinear(self, f: Callable[..., Array], F: Callable[..., Array] | ArrayLike, Q: ArrayLike,
                          u: ArrayLike | None = None) -> None:
        """``x̂ <- f(x̂, u)``, ``P <- A P Aᵀ + Q`` with ``A = F(x̂, u)`` (or a given matrix), before moving x̂."""
        A = np.asarray(F(self.x, u) if callable(F) else F, dtype=float)
        self._set_predicted(np.asarray(f(self.x, u), dtype=float).reshape(-1), A, Q)

    def update_nonlinear(self, z: ArrayLike, h: Callable[[Array], Array], H: Callable[[Array], Array] | ArrayLike,
                         R: ArrayLike, *, residual: Callable[[Array, Array], Array] | None = None,
                         joseph: bool | None = None, gate: float | None | str = "default") -> UpdateResult:
        """Condition on ``z = h(x) + r`` linearised at x̂: ``y = z ⊖ h(x̂)`` (``residual(z, ẑ)``, default
        ``z - ẑ``; pass one that wraps angles for bearings), ``H = ∂h/∂x |x̂``."""
        Hm = np.atleast_2d(np.asarray(H(self.x) if callable(H) else H, dtype=float))
        z = np.asarray(z, dtype=float).reshape(-1)
        zhat = np.asarray(h(self.x), dtype=float).reshape(-1)
        y = residual(z, zhat) if residual is not None else z - zhat
        R = np.asarray(R, dtype=float)
        S = Hm @ self.P @ Hm.T + R
        return self._apply(np.asarray(y, dtype=float), S, Hm, R, joseph, gate)
