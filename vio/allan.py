"""Allan deviation of static IMU recordings: white-noise density and bias random walk (lecture section 4).

Overlapping Allan variance of a rate signal ``y`` sampled every ``τ0`` with cluster size ``m`` (``τ = m τ0``),
from the integrated signal ``θ_k = τ0 Σ_{j<k} y_j``:

    ``σ²(τ) = Σ_k (θ_{k+2m} - 2 θ_{k+m} + θ_k)² / (2 τ² (N - 2m))``

For white noise of density ``N`` the deviation is ``N / √τ`` (slope -1/2 in log-log, value ``N`` at
``τ = 1 s``); for a bias random walk of density ``K`` it is ``K √(τ / 3)`` (slope +1/2, value ``K`` at
``τ = 3 s``). The two lines are read off as follows (``method``):

* ``"fit"`` (default): weighted least squares of ``σ²(τ) = N²/τ + K² τ/3`` over all τ (linear in ``N²``,
  ``K²``; weights from the Allan-variance confidence ``∝ (N/m)``), i.e. the -1/2 and +1/2 asymptotes fitted
  jointly, then read at τ = 1 and τ = 3.
* ``"slope"``: the classic reading: the line of slope -1/2 through the τ where the local log-log slope is
  nearest -1/2, evaluated at τ = 1; the line of slope +1/2 through the τ where it is nearest +1/2 (only
  among τ past the minimum), evaluated at τ = 3. It is biased when the regions overlap (both terms
  contribute everywhere).

Also reported: the bias instability ``B = min σ / 0.664`` (flat part).

Units: gyroscope rad/s -> ``N`` in rad/s/√Hz, ``K`` in rad/s²/√Hz; accelerometer m/s² -> m/s²/√Hz, m/s³/√Hz
(the Kalibr / EuRoC ``sensor.yaml`` convention, see :class:`vio.imu.ImuNoise`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vio.errors import InputError, VioError

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

AXES = ("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")


def octave_clusters(n: int, per_octave: int = 1, max_fraction: float = 0.1) -> NDArray[np.int64]:
    """Cluster sizes ``m`` spaced ``per_octave`` per factor 2, from 1 up to ``max_fraction · n``."""
    if n < 4:
        raise VioError(f"Allan deviation needs at least 4 samples, got {n}")
    top = max(1.0, max_fraction * n)
    m = np.unique(np.round(2.0 ** (np.arange(0, np.log2(top) * per_octave + 1) / per_octave)).astype(np.int64))
    return m[(m >= 1) & (2 * m < n)]


def allan_deviation(y: ArrayLike, rate_hz: float, m: ArrayLike | None = None, per_octave: int = 1,
                    full_overlap: bool = False) -> tuple[Array, Array, Array]:
    """Overlapping Allan deviation of the columns of ``y`` (``(N,)`` or ``(N, d)``) sampled at ``rate_hz``.

    Clusters start at every sample for ``m < 16`` and every ``m/8`` samples above (``full_overlap=True``: at
    every sample always; same expectation, the strided form is several times faster on long recordings).

    Returns ``tau`` (``(M,)`` s), ``adev`` (``(M,)`` or ``(M, d)``) and the number of clusters per τ ``(M,)``.
    """
    y = np.asarray(y, dtype=float)
    scalar = y.ndim == 1
    y = y.reshape(y.shape[0], -1)
    n = y.shape[0]
    if not np.all(np.isfinite(y)):
        raise VioError("Allan deviation: the signal has non-finite values")
    m = octave_clusters(n, per_octave) if m is None else np.asarray(m, dtype=np.int64).reshape(-1)
    if m.size == 0 or np.any(m < 1) or np.any(2 * m >= n):
        raise VioError(f"cluster sizes must satisfy 1 <= m < N/2 = {n / 2}")
    tau0 = 1.0 / rate_hz
    # remove the mean first: it cancels in the second difference but costs precision in the cumsum.
    # One contiguous row per axis: (d, N + 1).
    theta = np.zeros((y.shape[1], n + 1))
    np.cumsum((y - y.mean(axis=0)).T * tau0, axis=1, out=theta[:, 1:])
    adev = np.empty((m.size, y.shape[1]))
    for j in range(y.shape[1]):
        th = theta[j]
        for i, mi in enumerate(m):
            # start every ``step`` samples: fully overlapping for small m; for large m a stride of m/8 keeps
            # practically all the statistical efficiency at a fraction of the cost
            step = 1 if full_overlap else max(1, int(mi) // 8)
            mid = th[mi:n + 1 - mi:step]
            d = np.subtract(th[2 * mi::step], mid)              # θ_{k+2m} - 2θ_{k+m} + θ_k, in place
            d -= mid
            d += th[:n + 1 - 2 * mi:step]
            tau = mi * tau0
            adev[i, j] = np.sqrt(np.dot(d, d) / (2.0 * tau * tau * d.size))
    tau = m * tau0
    return tau, (adev[:, 0] if scalar else adev), (n + 1 - 2 * m).astype(np.int64)


@dataclass(frozen=True)
class AllanFit:
    """Noise read off one Allan curve: white-noise density ``N`` (σ at τ=1 of the -1/2 line), random walk
    ``K`` (σ at τ=3 of the +1/2 line; NaN when the curve never turns up), bias instability ``B``."""

    white_noise: float
    random_walk: float
    bias_instability: float
    tau_min: float


def fit_allan(tau: ArrayLike, adev: ArrayLike, n_samples: int | None = None, method: str = "fit",
              rate_hz: float | None = None) -> AllanFit:
    """Estimate ``N`` and ``K`` from one Allan curve (see the module docstring for ``method``)."""
    tau = np.asarray(tau, dtype=float)
    adev = np.asarray(adev, dtype=float)
    ok = np.isfinite(adev) & (adev > 0)
    tau, adev = tau[ok], adev[ok]
    if tau.size < 2:
        raise VioError("Allan fit needs at least two finite points")
    i_min = int(np.argmin(adev))
    B = float(adev[i_min] / 0.664)
    if method == "fit":
        # σ² = N²/τ + K² τ/3; relative variance of the Allan variance ~ 1 / (clusters) ∝ τ
        if n_samples is not None and rate_hz is not None:
            dof = np.maximum(n_samples / (tau * rate_hz) - 1.0, 1.0)
        else:
            dof = 1.0 / tau
        X = np.stack([1.0 / tau, tau / 3.0], axis=1)
        model = adev**2
        for _ in range(4):                                      # re-weight with the fitted model (IRLS)
            w = np.sqrt(dof) / model                            # 1 / std of σ² (relative std ~ 1/√dof)
            coef, *_ = np.linalg.lstsq(X * w[:, None], adev**2 * w, rcond=None)
            fitted = X @ np.maximum(coef, 0.0)
            if np.all(fitted > 0):
                model = fitted
        if coef[0] <= 0:                                        # no white-noise region: re-fit it alone
            coef[0] = np.min(adev**2 * tau)
        N = float(np.sqrt(coef[0]))
        K = float(np.sqrt(coef[1])) if coef[1] > 0 else float("nan")
        return AllanFit(N, K, B, float(tau[i_min]))
    if method == "slope":
        lt, la = np.log10(tau), np.log10(adev)
        slope = np.gradient(la, lt)
        i = int(np.argmin(np.abs(slope + 0.5)))
        N = float(10 ** (la[i] + 0.5 * lt[i]))                # line -1/2 through point i, at τ = 1
        K = float("nan")
        if i_min < tau.size - 1:
            j = i_min + int(np.argmin(np.abs(slope[i_min:] - 0.5)))
            K = float(10 ** (la[j] - 0.5 * lt[j] + 0.5 * np.log10(3.0)))   # line +1/2 at τ = 3
        return AllanFit(N, K, B, float(tau[i_min]))
    raise VioError(f"unknown Allan fit method '{method}' (fit or slope)")


@dataclass(frozen=True)
class AllanResult:
    """Allan curves and fits of the six IMU axes (``AXES`` order: gyro xyz, accel xyz)."""

    tau: Array
    adev: Array                       # (M, 6)
    fits: tuple[AllanFit, ...]
    rate_hz: float
    n_samples: int

    def summary(self) -> dict[str, float]:
        """Mean over the three axes of each sensor, in the ``ImuNoise`` field names."""
        g, a = self.fits[:3], self.fits[3:]
        return {
            "gyro_noise": float(np.mean([f.white_noise for f in g])),
            "gyro_walk": float(np.mean([f.random_walk for f in g])),
            "accel_noise": float(np.mean([f.white_noise for f in a])),
            "accel_walk": float(np.mean([f.random_walk for f in a])),
        }


def analyse_imu(t_ns: ArrayLike, gyro: ArrayLike, accel: ArrayLike, method: str = "fit", per_octave: int = 2
                ) -> AllanResult:
    """Allan deviation and noise fit of all six axes of a static recording."""
    t_ns = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    if t_ns.size < 8:
        raise VioError(f"static recording too short for an Allan analysis: {t_ns.size} samples")
    dt = np.diff(t_ns)
    if np.any(dt <= 0):
        raise VioError("IMU timestamps must increase strictly")
    rate = 1e9 / float(np.median(dt))
    gaps = int(np.count_nonzero(dt > 1.5 * np.median(dt)))
    if gaps:
        log.warning("%d gaps longer than 1.5 sample periods (longest %.3g s): the Allan deviation assumes "
                    "uniform sampling", gaps, float(dt.max()) * 1e-9)
    y = np.hstack([np.asarray(gyro, dtype=float).reshape(-1, 3), np.asarray(accel, dtype=float).reshape(-1, 3)])
    tau, adev, _ = allan_deviation(y, rate, per_octave=per_octave)
    fits = tuple(fit_allan(tau, adev[:, i], y.shape[0], method, rate) for i in range(6))
    return AllanResult(tau, adev, fits, rate, int(y.shape[0]))


# ----------------------------------------------------------------------------------------------
# a small reader for ASL ``imu0/data.csv`` (t_ns, w_xyz [rad/s], a_xyz [m/s²])
# ----------------------------------------------------------------------------------------------
def read_asl_imu_csv(path: str | Path) -> tuple[NDArray[np.int64], Array, Array]:
    """``(t_ns, gyro (N,3), accel (N,3))`` from an ASL ``imu0/data.csv``. Accepts the ``imu0`` folder or the
    ``mav0`` folder too. Raises :class:`InputError` naming file, line and field."""
    p = Path(path)
    if p.is_dir():
        for cand in (p / "data.csv", p / "imu0" / "data.csv", p / "mav0" / "imu0" / "data.csv"):
            if cand.is_file():
                p = cand
                break
        else:
            raise InputError("no imu0/data.csv in this folder", file=path)
    from vio.io.asl import read_imu_csv  # the one ASL IMU reader (validation, errors naming file/line/field)

    imu, _ = read_imu_csv(p)
    return imu.t_ns, imu.gyro, imu.accel


def plot_allan(result: AllanResult, path: str | Path, title: str = "") -> None:
    """Log-log Allan deviation of the six axes with the fitted -1/2 and +1/2 lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for s, ax in enumerate(axes):
        for i in range(3):
            k = 3 * s + i
            line, = ax.loglog(result.tau, result.adev[:, k], label=AXES[k])
            f = result.fits[k]
            ax.loglog(result.tau, f.white_noise / np.sqrt(result.tau), ":", color=line.get_color(), lw=0.8)
            if np.isfinite(f.random_walk):
                ax.loglog(result.tau, f.random_walk * np.sqrt(result.tau / 3), "--", color=line.get_color(), lw=0.8)
        ax.set_xlabel("τ [s]")
        ax.set_ylabel("Allan deviation " + ("[rad/s]" if s == 0 else "[m/s²]"))
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
        ax.set_title(("gyroscope" if s == 0 else "accelerometer") + (f" — {title}" if title else ""))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
