"""Filter state as typed blocks, and the one class that owns the covariance.

Every estimated quantity is a :class:`Block`: it knows its error-state size, its offset into the
covariance (``None`` while it is not in the state) and how to apply a correction ``dx``. The
:class:`StateManager` is the only code that adds, clones, marginalises blocks and touches ``P``;
updaters hand it ``(blocks, H, residual, R)`` where the columns of ``H`` follow the order of
``blocks``. Nothing else computes offsets.

Conventions (``CONVENTIONS.md``): orientation ``R_GI`` with right perturbation
``R = R_hat Exp(δθ)``; positions, velocities and biases additive. IMU error order
``[δθ, δp, δv, δbg, δba]``; a pose clone's error order ``[δθ, δp]``.

First-estimate Jacobians (FEJ): :class:`ImuState` and :class:`PoseClone` keep ``*_fej`` copies —
the value a quantity had when it was first estimated (the propagated value, before any update).
Jacobians are evaluated there, so that the linearised system keeps the unobservable directions
(global position, yaw) of the nonlinear one.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import solve_triangular

from vio.errors import EstimationError
from vio.geometry import so3_exp

Array = NDArray[np.float64]


class Block:
    """One piece of the state: ``size`` error-state dimensions at ``offset`` in ``P``."""

    size: int = 0

    def __init__(self) -> None:
        self.offset: int | None = None

    @property
    def slice(self) -> slice:
        if self.offset is None:
            raise EstimationError(f"{type(self).__name__} is not in the state")
        return slice(self.offset, self.offset + self.size)

    def apply(self, dx: Array) -> None:  # pragma: no cover - interface
        raise NotImplementedError


class VectorBlock(Block):
    """A Euclidean parameter (time offset, intrinsics, landmark positions, ...), additive correction."""

    def __init__(self, value: Array, name: str = "vector") -> None:
        super().__init__()
        self.value = np.array(value, dtype=float).reshape(-1)
        self.size = int(self.value.size)
        self.name = name
        self.fej = self.value.copy()

    def apply(self, dx: Array) -> None:
        self.value = self.value + dx


class PoseBlock(Block):
    """A rigid pose ``(R, p)`` with error ``[δθ, δp]`` (right perturbation on ``R``).

    Used for clones, and later for the camera-IMU extrinsic (``R_IC, p_CinI``).
    """

    size = 6

    def __init__(self, R: Array, p: Array) -> None:
        super().__init__()
        self.R = np.array(R, dtype=float)
        self.p = np.array(p, dtype=float)
        self.R_fej = self.R.copy()
        self.p_fej = self.p.copy()

    def apply(self, dx: Array) -> None:
        self.R = self.R @ so3_exp(dx[0:3])
        self.p = self.p + dx[3:6]


class PoseClone(PoseBlock):
    """The IMU pose ``R_GI, p_IinG`` stochastically cloned at image time ``t_ns``."""

    def __init__(self, t_ns: int, R: Array, p: Array, R_fej: Array, p_fej: Array) -> None:
        super().__init__(R, p)
        self.t_ns = int(t_ns)
        self.R_fej = np.array(R_fej, dtype=float)
        self.p_fej = np.array(p_fej, dtype=float)


class ImuState(Block):
    """``R_GI, p_IinG, v_IinG, bg, ba`` at time ``t_ns``; error ``[δθ, δp, δv, δbg, δba]``."""

    size = 15
    TH = slice(0, 3)
    P = slice(3, 6)
    V = slice(6, 9)
    BG = slice(9, 12)
    BA = slice(12, 15)

    def __init__(self, t_ns: int, R: Array, p: Array, v: Array, bg: Array, ba: Array) -> None:
        super().__init__()
        self.t_ns = int(t_ns)
        self.R = np.array(R, dtype=float)
        self.p = np.array(p, dtype=float)
        self.v = np.array(v, dtype=float)
        self.bg = np.array(bg, dtype=float)
        self.ba = np.array(ba, dtype=float)
        self.set_fej()

    def set_fej(self) -> None:
        """Record the current values as first estimates (called after each propagation)."""
        self.R_fej = self.R.copy()
        self.p_fej = self.p.copy()
        self.v_fej = self.v.copy()

    def apply(self, dx: Array) -> None:
        self.R = self.R @ so3_exp(dx[0:3])
        self.p = self.p + dx[3:6]
        self.v = self.v + dx[6:9]
        self.bg = self.bg + dx[9:12]
        self.ba = self.ba + dx[12:15]

    def copy(self) -> ImuState:
        out = ImuState(self.t_ns, self.R, self.p, self.v, self.bg, self.ba)
        out.R_fej, out.p_fej, out.v_fej = self.R_fej.copy(), self.p_fej.copy(), self.v_fej.copy()
        return out


class StateManager:
    """Owns the covariance ``P`` and the ordered list of blocks in it.

    Layout: the IMU block first, then any other block in the order it was added. Offsets are
    assigned here and nowhere else; :meth:`marginalize` shifts them.
    """

    def __init__(self, imu: ImuState, P_imu: Array) -> None:
        self.imu = imu
        self.blocks: list[Block] = []
        self.clones: OrderedDict[int, PoseClone] = OrderedDict()
        self.P = np.zeros((0, 0))
        self.add_block(imu, P_imu)

    # ---------------------------------------------------------------------------------------
    @property
    def dim(self) -> int:
        return int(self.P.shape[0])

    def _index(self, blocks: Sequence[Block]) -> Array:
        return np.concatenate([np.arange(b.offset, b.offset + b.size) for b in blocks]) if blocks else \
            np.zeros(0, dtype=int)

    def cov(self, blocks: Sequence[Block]) -> Array:
        """Marginal covariance of ``blocks`` (in the given order)."""
        idx = self._index(blocks)
        return self.P[np.ix_(idx, idx)]

    def add_block(self, block: Block, P_block: Array, cross: Array | None = None) -> None:
        """Append ``block`` with covariance ``P_block`` and cross-covariance ``cross`` (dim x size)."""
        n, k = self.dim, block.size
        P = np.zeros((n + k, n + k))
        P[:n, :n] = self.P
        P[n:, n:] = P_block
        if cross is not None:
            P[:n, n:] = cross
            P[n:, :n] = cross.T
        self.P = P
        block.offset = n
        self.blocks.append(block)

    def add_block_coupled(self, block: Block, P_block: Array, J_imu: Array) -> None:
        """Append ``block`` (independent of everything else, covariance ``P_block``) when the current IMU
        estimate was derived from the block's value: ``δI = δI₀ + J_imu δx`` (``J_imu``: 15 x size), with
        ``δI₀`` the error the IMU covariance describes so far. Adds ``J P_xx Jᵀ`` to ``P_II`` and the cross
        terms ``J P_xx``; the IMU's cross terms with other blocks stay."""
        self.add_block(block, P_block)
        s, x = self.imu.slice, block.slice
        cross = J_imu @ P_block
        self.P[s, x] = cross
        self.P[x, s] = cross.T
        P_II = self.P[s, s] + cross @ J_imu.T
        self.P[s, s] = 0.5 * (P_II + P_II.T)

    # ---------------------------------------------------------------------------------------
    def propagate(self, Phi: Array, Q: Array) -> None:
        """IMU block ``P_II <- Φ P_II Φᵀ + Q``, cross terms ``P_Ix <- Φ P_Ix``."""
        s = self.imu.slice
        P = self.P
        P_II = Phi @ P[s, s] @ Phi.T + Q
        rows = Phi @ P[s, :]
        P[s, :] = rows
        P[:, s] = rows.T
        P[s, s] = 0.5 * (P_II + P_II.T)

    def propagate_with(self, Phi: Array, Phi_x: Array, blocks: Sequence[Block], Q: Array) -> None:
        """IMU propagation whose transition also reads constant blocks ``x`` (e.g. IMU intrinsics):
        ``δI' = Φ δI + Φ_x δx + n``, the blocks themselves unchanged (identity). Sets
        ``P_II <- [Φ Φ_x] P_[I,x] [Φ Φ_x]ᵀ + Q`` and ``P_I· <- Φ P_I· + Φ_x P_x·`` for every other block
        (including the cross terms with ``x``)."""
        s = self.imu.slice
        idx = self._index([self.imu, *blocks])
        M = np.hstack([Phi, Phi_x])
        P = self.P
        rows = M @ P[idx, :]
        P_II = rows[:, idx] @ M.T + Q
        P[s, :] = rows
        P[:, s] = rows.T
        P[s, s] = 0.5 * (P_II + P_II.T)

    def clone_imu(self, t_ns: int, extra: tuple[Block, Array] | None = None) -> PoseClone:
        """Stochastic cloning of the IMU pose: augment ``P`` with ``J P Jᵀ``, ``J`` selecting [δθ, δp].

        ``extra = (block, J_b)`` adds a dependency of the clone's error on another block,
        ``δx_clone = δx_IMU[0:6] + J_b δx_block`` (``J_b`` 6 x block.size) — the camera-IMU time offset:
        the clone stands for the pose at ``t + t_d``, ``J_b = [ω; v]`` (``backend/calibration.py``).
        The clone is keyed by ``t_ns``.
        """
        imu = self.imu
        c = PoseClone(t_ns, imu.R, imu.p, imu.R_fej, imu.p_fej)
        idx = np.arange(imu.offset, imu.offset + 6)  # [δθ, δp] are the first 6 IMU errors
        cross = self.P[:, idx]
        if extra is None:
            self.add_block(c, cross[idx, :], cross)
        else:
            b, J = extra
            cross = cross + self.P[:, b.slice] @ J.T                  # Cov(x, clone)
            P_cc = cross[idx, :] + J @ cross[b.slice, :]
            self.add_block(c, 0.5 * (P_cc + P_cc.T), cross)
        self.clones[int(t_ns)] = c
        return c

    def marginalize(self, block: Block) -> None:
        """Remove ``block`` from the state and shift the offsets of the blocks after it."""
        s = block.slice
        keep = np.r_[0:s.start, s.stop:self.dim]
        self.P = self.P[np.ix_(keep, keep)]
        self.blocks.remove(block)
        for b in self.blocks:
            if b.offset is not None and b.offset > s.start:
                b.offset -= block.size
        block.offset = None
        if isinstance(block, PoseClone):
            self.clones.pop(block.t_ns, None)

    def reparametrize(self, block: Block, J: Array, blocks: Sequence[Block]) -> None:
        """Replace ``block``'s error by ``δb' = J δ[blocks]`` (``blocks`` may include ``block`` itself), e.g. a
        SLAM landmark's anchor change: its rows of ``P`` become ``J P[blocks, :]``, its own block
        ``J P[blocks, blocks] Jᵀ``. The caller sets the block's new value."""
        idx = self._index(blocks)
        s = block.slice
        rows = J @ self.P[idx, :]                   # (k, n), from the old P
        P_bb = rows[:, idx] @ J.T
        self.P[s, :] = rows
        self.P[:, s] = rows.T
        self.P[s, s] = 0.5 * (P_bb + P_bb.T)

    # ---------------------------------------------------------------------------------------
    def update(self, blocks: Sequence[Block], H: Array, r: Array, R: float | Array,
               chi2_threshold: float | None = None, t_ns: int | None = None) -> bool:
        """EKF update with ``H`` (rows x Σ block sizes, columns in ``blocks`` order).

        ``R`` is a scalar (isotropic noise variance), a vector (diagonal) or a full matrix. Uses
        ``P <- P - W S⁻¹ Wᵀ`` with ``W = P Hᵀ`` through the Cholesky factor ``S = L Lᵀ``:
        ``Y = L⁻¹ Wᵀ``, ``P <- P - YᵀY`` (symmetric by construction). With ``chi2_threshold`` the update
        is skipped (returns False) when
        ``rᵀ S⁻¹ r`` exceeds it.
        """
        idx = self._index(blocks)
        m = r.shape[0]
        if m == 0:
            return False
        PHt = self.P[:, idx] @ H.T                       # (n, m)
        S = H @ PHt[idx, :]
        if np.ndim(R) == 0:
            S[np.diag_indices(m)] += R
        elif np.ndim(R) == 1:
            S[np.diag_indices(m)] += R
        else:
            S += R
        try:
            L = np.linalg.cholesky(S)
        except np.linalg.LinAlgError as e:
            raise EstimationError("innovation covariance is not positive definite", t_ns=t_ns) from e
        # Y = L⁻¹ [Wᵀ, r]:  P <- P - YᵀY (symmetric by construction), dx = Yᵀ (L⁻¹ r)
        Y = solve_triangular(L, np.column_stack([PHt.T, r]), lower=True, check_finite=False)
        y = Y[:, -1]
        if chi2_threshold is not None and float(y @ y) > chi2_threshold:
            return False
        Yw = Y[:, :-1]
        dx = Yw.T @ y
        self.P -= Yw.T @ Yw
        self.P = 0.5 * (self.P + self.P.T)           # remove BLAS round-off asymmetry
        d = np.diagonal(self.P)
        if not np.all(np.isfinite(dx)) or not np.all(d > 0):
            raise EstimationError("covariance lost positive definiteness in an update", t_ns=t_ns)
        self.apply_correction(dx)
        return True

    def apply_correction(self, dx: Array) -> None:
        """Apply ``dx`` to every block; the rotation parts of pose-like blocks in one batched ``Exp``."""
        rot = [b for b in self.blocks if isinstance(b, (PoseBlock, ImuState)) and b.offset is not None]
        if rot:
            offs = np.array([b.offset for b in rot])
            dth = dx[offs[:, None] + np.arange(3)]
            dR = so3_exp(dth)
            for b, R in zip(rot, dR):
                o = b.offset
                b.R = b.R @ R
                if isinstance(b, ImuState):
                    b.p = b.p + dx[o + 3:o + 6]
                    b.v = b.v + dx[o + 6:o + 9]
                    b.bg = b.bg + dx[o + 9:o + 12]
                    b.ba = b.ba + dx[o + 12:o + 15]
                else:
                    b.p = b.p + dx[o + 3:o + 6]
        for b in self.blocks:
            if b.offset is not None and not isinstance(b, (PoseBlock, ImuState)):
                b.apply(dx[b.offset:b.offset + b.size])

    def check(self, t_ns: int | None = None) -> None:
        """Raise :class:`EstimationError` when ``P`` or the IMU state is not finite / not SPD."""
        if not np.all(np.isfinite(self.P)) or not np.all(np.isfinite(self.imu.p)) \
                or not np.all(np.isfinite(self.imu.R)):
            raise EstimationError("state or covariance is not finite (NaN/inf)", t_ns=t_ns)
        if not np.all(np.diagonal(self.P) > 0):
            raise EstimationError("covariance has a non-positive diagonal", t_ns=t_ns)

    def is_spd(self, exclude: Sequence[Block] = ()) -> bool:
        """Whether ``P`` (without the blocks in ``exclude``) is symmetric positive definite.

        Right after cloning, the newest clone duplicates the IMU pose exactly, so the full ``P`` is only
        semi-definite until the next propagation; pass that clone in ``exclude`` to test the rest.
        """
        keep = self._index([b for b in self.blocks if b not in exclude])
        try:
            np.linalg.cholesky(self.P[np.ix_(keep, keep)])
            return True
        except np.linalg.LinAlgError:
            return False
