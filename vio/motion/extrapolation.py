"""Extrapolation and constant-latency compensation (lecture section 3).

Models, in the lecture's state form (``x_{n+1} = A(Δt) x_n + noise``):

* constant velocity ``"cv"``: ``x = [p; v]``, ``A = [[I, Δt I], [0, I]]`` (:func:`cv_transition`);
  ``p_{n+1} = p_n + v_n Δt + ε``, ``v_{n+1} = v_n + κ``;
* constant acceleration ``"ca"``: ``x = [p; v; a]``, ``A = [[I, Δt I, ½Δt² I], [0, I, Δt I], [0, 0, I]]``
  (:func:`ca_transition`); ``v_{n+1} = v_n + a_n Δt``, ``a_{n+1} = a_n + ξ``. (The ``½Δt²`` term makes the
  position exact for constant acceleration; the lecture's slide only writes the velocity row.)
* orientation: ``"constant_rate"`` ``R(t) = R_n Exp(ω_n (t - t_n))`` with the body rate
  ``ω_n = Log(R_{n-i}ᵀ R_n) / (t_n - t_{n-i})``, or ``"hold"`` (``R(t) = R_n``).

The state at the newest sample ``n`` is estimated from the samples so far, as in the lecture:
velocity from one step ``v_n = (p_n - p_{n-1}) / (t_n - t_{n-1})`` or averaged over the last ``i`` steps
``v_n = (p_n - p_{n-i}) / (t_n - t_{n-i})`` (the time-weighted mean of the ``i`` step velocities). For "ca" two
such ``i``-step velocities (at the midpoints of their windows) give ``a_n``, and ``v_n`` is moved from the
newest midpoint to ``t_n`` with it — exact for a parabola.

Latency: a fix that refers to time ``t_k`` is available only at ``t_k + d``. :func:`compensate_latency`
predicts each fix forward to the time it arrives ("now"), using only fixes available by then.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vio.errors import VioError
from vio.geometry import quat_to_rot, rot_to_quat, so3_exp, so3_log
from vio.trajectory import Trajectory

Array = NDArray[np.float64]

MODELS = ("cv", "ca")
ROTATION_MODELS = ("constant_rate", "hold")


# ----------------------------------------------------------------------------------------------
# state form
# ----------------------------------------------------------------------------------------------
def cv_transition(dt: float, dim: int = 3) -> Array:
    """Constant-velocity transition ``[[I, Δt I], [0, I]]`` of ``x = [p; v]`` (``2 dim`` square)."""
    I = np.eye(dim)
    return np.block([[I, dt * I], [np.zeros((dim, dim)), I]])


def ca_transition(dt: float, dim: int = 3) -> Array:
    """Constant-acceleration transition of ``x = [p; v; a]`` (``3 dim`` square)."""
    I, Z = np.eye(dim), np.zeros((dim, dim))
    return np.block([[I, dt * I, 0.5 * dt * dt * I], [Z, I, dt * I], [Z, Z, I]])


def cv_process_noise(dt: float, q: float, dim: int = 3) -> Array:
    """Discrete ``Q`` of the constant-velocity model driven by white acceleration of density ``q``
    [(m/s²)²/Hz]: ``q [[Δt³/3, Δt²/2], [Δt²/2, Δt]] ⊗ I``."""
    return q * np.kron(np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]), np.eye(dim))


def ca_process_noise(dt: float, q: float, dim: int = 3) -> Array:
    """Discrete ``Q`` of the constant-acceleration model driven by white jerk of density ``q``."""
    M = np.array([[dt**5 / 20, dt**4 / 8, dt**3 / 6],
                  [dt**4 / 8, dt**3 / 3, dt**2 / 2],
                  [dt**3 / 6, dt**2 / 2, dt]])
    return q * np.kron(M, np.eye(dim))


def transition(model: str, dt: float, dim: int = 3) -> Array:
    """``A(Δt)`` of ``model`` (``"cv"`` or ``"ca"``)."""
    if model == "cv":
        return cv_transition(dt, dim)
    if model == "ca":
        return ca_transition(dt, dim)
    raise VioError(f"unknown motion model '{model}' (choose from {', '.join(MODELS)})")


# ----------------------------------------------------------------------------------------------
# state estimates from the samples so far
# ----------------------------------------------------------------------------------------------
def min_samples(model: str, steps: int = 1) -> int:
    """Samples needed up to and including the anchor: ``steps + 1`` for cv, ``2 steps + 1`` for ca."""
    if steps < 1:
        raise VioError(f"steps must be >= 1, got {steps}")
    if model not in MODELS:
        raise VioError(f"unknown motion model '{model}' (choose from {', '.join(MODELS)})")
    return steps + 1 if model == "cv" else 2 * steps + 1


def _indices(n: ArrayLike, need: int, size: int) -> NDArray[np.int64]:
    n = np.asarray(n, dtype=np.int64).reshape(-1)
    if np.any(n < need - 1) or np.any(n >= size):
        bad = int(n[(n < need - 1) | (n >= size)][0])
        raise VioError(f"sample {bad}: the model needs {need} samples up to the anchor ({size} available)")
    return n


def velocity_estimate(t_s: ArrayLike, p: ArrayLike, n: ArrayLike, steps: int = 1) -> Array:
    """``v_n = (p_n - p_{n-i}) / (t_n - t_{n-i})`` with ``i = steps`` (``steps=1``: the one-step velocity)."""
    t_s = np.asarray(t_s, dtype=float)
    p = np.asarray(p, dtype=float)
    n = _indices(n, steps + 1, t_s.size)
    return (p[n] - p[n - steps]) / (t_s[n] - t_s[n - steps])[:, None]


def state_estimate(t_s: ArrayLike, p: ArrayLike, n: ArrayLike, model: str = "cv", steps: int = 1) -> Array:
    """State ``[p; v]`` (cv) or ``[p; v; a]`` (ca) at samples ``n`` from the samples up to ``n``, ``(N, 2d|3d)``."""
    t_s = np.asarray(t_s, dtype=float)
    p = np.asarray(p, dtype=float)
    p = p.reshape(p.shape[0], -1)
    n = _indices(n, min_samples(model, steps), t_s.size)
    v1 = (p[n] - p[n - steps]) / (t_s[n] - t_s[n - steps])[:, None]
    if model == "cv":
        return np.concatenate([p[n], v1], axis=1)
    v0 = (p[n - steps] - p[n - 2 * steps]) / (t_s[n - steps] - t_s[n - 2 * steps])[:, None]
    mid1 = 0.5 * (t_s[n] + t_s[n - steps])
    mid0 = 0.5 * (t_s[n - steps] + t_s[n - 2 * steps])
    a = (v1 - v0) / (mid1 - mid0)[:, None]
    v = v1 + a * (t_s[n] - mid1)[:, None]
    return np.concatenate([p[n], v, a], axis=1)


def angular_rate_estimate(t_s: ArrayLike, R: ArrayLike, n: ArrayLike, steps: int = 1) -> Array:
    """Body angular rate ``ω_n = Log(R_{n-i}ᵀ R_n) / (t_n - t_{n-i})`` (``R`` is ``(N, 3, 3)``)."""
    t_s = np.asarray(t_s, dtype=float)
    R = np.asarray(R, dtype=float)
    n = _indices(n, steps + 1, t_s.size)
    return so3_log(np.swapaxes(R[n - steps], -1, -2) @ R[n]) / (t_s[n] - t_s[n - steps])[:, None]


def predict_state(x: ArrayLike, dt: ArrayLike, model: str = "cv") -> Array:
    """``A(Δt) x`` for a stack of states ``x`` ``(N, 2d|3d)`` and horizons ``dt`` ``(N,)`` [s]."""
    x = np.atleast_2d(np.asarray(x, dtype=float))
    dt = np.broadcast_to(np.asarray(dt, dtype=float), (x.shape[0],))
    blocks = 2 if model == "cv" else 3
    if model not in MODELS:
        raise VioError(f"unknown motion model '{model}' (choose from {', '.join(MODELS)})")
    d = x.shape[1] // blocks
    # the stack of transition matrices A(Δt_n), built blockwise as in transition()
    I = np.eye(d)
    A = np.zeros((dt.size, blocks * d, blocks * d))
    for r in range(blocks):
        for c in range(r, blocks):
            coef = dt ** (c - r) / (1.0 if c - r < 2 else 2.0)
            A[:, r * d:(r + 1) * d, c * d:(c + 1) * d] = coef[:, None, None] * I
    return np.einsum("nij,nj->ni", A, x)


# ----------------------------------------------------------------------------------------------
# trajectories
# ----------------------------------------------------------------------------------------------
def extrapolate(traj: Trajectory, t_ns: ArrayLike, model: str = "cv", steps: int = 1,
                rotation: str = "constant_rate", latency_s: float = 0.0) -> Trajectory:
    """Poses at ``t_ns``, each predicted from the samples available then.

    A sample ``k`` is available at time ``t`` when ``t_k <= t - latency_s``; the newest available one is the
    anchor ``n`` and the pose is ``A(t - t_n) x_n`` (position) and the ``rotation`` model (orientation).
    A query that coincides with a sample (and ``latency_s == 0``) returns that sample.
    Raises :class:`VioError` when fewer than :func:`min_samples` samples are available.
    Output ``velocities`` are the predicted velocities.
    """
    if rotation not in ROTATION_MODELS:
        raise VioError(f"unknown rotation model '{rotation}' (choose from {', '.join(ROTATION_MODELS)})")
    if latency_s < 0:
        raise VioError(f"latency must be >= 0 s, got {latency_s}")
    need = min_samples(model, steps)
    t_q = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    avail = t_q - int(round(latency_s * 1e9))
    n = np.searchsorted(traj.t_ns, avail, side="right") - 1
    if np.any(n < need - 1):
        bad = int(np.flatnonzero(n < need - 1)[0])
        raise VioError(f"query t={int(t_q[bad])} ns: model '{model}' with {steps} step(s) needs {need} samples "
                       f"available by then, found {int(n[bad]) + 1}")
    t0 = traj.t_ns[0]
    t_s = (traj.t_ns - t0).astype(np.float64) * 1e-9
    dt = (t_q - traj.t_ns[n]).astype(np.float64) * 1e-9
    x = predict_state(state_estimate(t_s, traj.positions_xyz, n, model, steps), dt, model)
    R_all = quat_to_rot(traj.quat_xyzw)
    R = R_all[n]
    if rotation == "constant_rate":
        w = angular_rate_estimate(t_s, R_all, n, steps)
        R = R @ so3_exp(w * dt[:, None])
    return Trajectory(t_q, x[:, :3], rot_to_quat(R), velocities=x[:, 3:6], name=traj.name)


def compensate_latency(fixes: Trajectory, latency_s: float, now_ns: ArrayLike | None = None,
                       model: str = "cv", steps: int = 1, rotation: str = "constant_rate",
                       stamped_on_arrival: bool = False) -> Trajectory:
    """Constant-latency compensation: predict late fixes forward to "now".

    ``fixes.t_ns`` are the times the fixes refer to; with ``stamped_on_arrival=True`` they are arrival times
    and are first moved back by ``latency_s``. ``now_ns`` (default: each fix's arrival time
    ``t_k + latency_s``) are the times the poses are wanted at; each uses only the fixes that have arrived by
    then. Returns the predicted poses at ``now_ns``. Fixes too early to have the model's history are
    dropped from the default ``now_ns``.
    """
    d_ns = int(round(latency_s * 1e9))
    if stamped_on_arrival:
        fixes = Trajectory(fixes.t_ns - d_ns, fixes.positions_xyz, fixes.quat_xyzw, name=fixes.name)
    if now_ns is None:
        need = min_samples(model, steps)
        now_ns = fixes.t_ns[need - 1:] + d_ns
    return extrapolate(fixes, now_ns, model=model, steps=steps, rotation=rotation, latency_s=latency_s)
