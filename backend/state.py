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
    """One piece of the state: ``size`` error-state dimensions at ``offset`` in ``P``.

    ``in_world`` says whether the block holds quantities expressed in the world frame ``G`` (IMU state, pose
    clones, global landmark positions): those move when :meth:`StateManager.change_frame` moves the world.
    """

    size: int = 0
    in_world: bool = False

    def __init__(self) -> None:
        self.offset: int | None = None

    @property
    def in_state(self) -> bool:
        return self.offset is not None

    @property
    def slice(self) -> slice:
        if self.offset is None:
            raise EstimationError(f"{type(self).__name__} is not in the state")
        return slice(self.offset, self.offset + self.size)

    def apply(self, dx: Array) -> None:  # pragma: no cover - interface
        raise NotImplementedError


class VectorBlock(Block):
    """A Euclidean parameter (time offset, intrinsics, landmark positions, ...), additive correction.

    ``world_point=True``: the value is a point ``p_FinG`` (3) in the world frame (a global SLAM landmark).
    """

    def __init__(self, value: Array, name: str = "vector", world_point: bool = False) -> None:
        super().__init__()
        self.value = np.array(value, dtype=float).reshape(-1)
        self.size = int(self.value.size)
        self.name = name
        self.fej = self.value.copy()
        if world_point and self.size != 3:
            raise EstimationError(f"a world point block has 3 values, {name} has {self.size}")
        self.in_world = bool(world_point)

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

    in_world = True

    def __init__(self, t_ns: int, R: Array, p: Array, R_fej: Array, p_fej: Array) -> None:
        super().__init__(R, p)
        self.t_ns = int(t_ns)
        self.R_fej = np.array(R_fej, dtype=float)
        self.p_fej = np.array(p_fej, dtype=float)


class ImuState(Block):
    """``R_GI, p_IinG, v_IinG, bg, ba`` at time ``t_ns``; error ``[δθ, δp, δv, δbg, δba]``."""

    size = 15
    in_world = True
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


class Columns:
    """Column layout of a Jacobian over an ordered list of blocks (OpenVINS's ``Hx_mapping``).

    Updaters build their ``H`` against a short list of blocks, never against global offsets: ``lead`` columns
    first (e.g. a feature's 3 position columns that the null-space projection removes), then each block's
    ``size`` columns in order. ``cols[b]`` is block ``b``'s slice, ``cols.part(b, ImuState.V)`` a part of it,
    ``cols.span(bs)`` the slice covering consecutive blocks ``bs`` (to fill them in one vectorised
    assignment, e.g. ``H[:, cols.span(clones)].reshape(n, K, 6)``).
    """

    def __init__(self, blocks: Sequence[Block], lead: int = 0) -> None:
        self.blocks = list(blocks)
        self.lead = int(lead)
        self._start: dict[int, int] = {}
        o = self.lead
        for b in self.blocks:
            self._start.setdefault(id(b), o)
            o += b.size
        self.size = o

    @property
    def state_size(self) -> int:
        """Columns that belong to blocks (without the ``lead`` ones)."""
        return self.size - self.lead

    def __getitem__(self, block: Block) -> slice:
        o = self._start[id(block)]
        return slice(o, o + block.size)

    def __contains__(self, block: Block) -> bool:
        return id(block) in self._start

    def part(self, block: Block, sub: slice) -> slice:
        """Columns of the part ``sub`` (a slice within the block, e.g. ``ImuState.V``) of ``block``."""
        o = self._start[id(block)]
        return slice(o + sub.start, o + sub.stop)

    def span(self, blocks: Sequence[Block]) -> slice:
        """The columns of consecutive ``blocks`` of this layout as one slice."""
        if not blocks:
            return slice(self.lead, self.lead)
        first, last = self[blocks[0]], self[blocks[-1]]
        if last.stop - first.start != sum(b.size for b in blocks):
            raise EstimationError("Columns.span() needs blocks that are consecutive in the layout")
        return slice(first.start, last.stop)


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

    @classmethod
    def from_joint(cls, imu: ImuState, clones: Sequence[PoseClone], P_joint: Array) -> StateManager:
        """A state holding ``imu`` and ``clones`` (oldest first) with the joint covariance ``P_joint`` over
        ``[imu, clones...]`` in that order (e.g. the result of a visual-inertial alignment)."""
        n = imu.size + sum(c.size for c in clones)
        P_joint = np.asarray(P_joint, dtype=float)
        if P_joint.shape != (n, n) or not np.all(np.isfinite(P_joint)):
            raise EstimationError(f"from_joint(): the joint covariance must be a finite {n}x{n} matrix")
        sm = cls(imu, P_joint[:imu.size, :imu.size].copy())
        sm.P = 0.5 * (P_joint + P_joint.T)
        o = imu.size
        for c in clones:
            c.offset = o
            o += c.size
            sm.blocks.append(c)
            sm.clones[int(c.t_ns)] = c
        return sm

    # ---------------------------------------------------------------------------------------
    @property
    def dim(self) -> int:
        return int(self.P.shape[0])

    @property
    def newest_clone(self) -> PoseClone | None:
        return next(reversed(self.clones.values())) if self.clones else None

    @property
    def oldest_clone(self) -> PoseClone | None:
        return next(iter(self.clones.values())) if self.clones else None

    def _index(self, blocks: Sequence[Block]) -> Array:
        return np.concatenate([np.arange(b.offset, b.offset + b.size) for b in blocks]) if blocks else \
            np.zeros(0, dtype=int)

    def cov(self, blocks: Sequence[Block]) -> Array:
        """Marginal covariance of ``blocks`` (in the given order)."""
        idx = self._index(blocks)
        return self.P[np.ix_(idx, idx)]

    def cov_batch(self, block_lists: Sequence[Sequence[Block]]) -> Array:
        """Marginal covariances ``(L, D, D)`` of ``L`` lists of blocks of the same total size ``D`` (a block
        repeated in a list repeats its rows and columns)."""
        if not block_lists:
            return np.zeros((0, 0, 0))
        idx = np.stack([self._index(bl) for bl in block_lists])
        return self.P[idx[:, :, None], idx[:, None, :]]

    def add_noise(self, blocks: Sequence[Block], Q: Array) -> None:
        """Process noise on ``blocks``: ``P[b, b] += Q`` (``Q`` a vector: the diagonal; or a full matrix over
        the blocks in the given order), e.g. the random walk of landmarks whose tracks drift."""
        idx = self._index(blocks)
        Q = np.asarray(Q, dtype=float)
        if Q.ndim == 1:
            self.P[idx, idx] += Q
        else:
            self.P[np.ix_(idx, idx)] += 0.5 * (Q + Q.T)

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

    def add_invertible(self, block: Block, blocks: Sequence[Block], H_f: Array, H_x: Array, r: Array,
                       R: float | Array) -> None:
        """Add ``block`` initialised from an invertible measurement ``r = H_f δf + H_x δx + n`` (``H_f``
        square, ``δx`` the errors of ``blocks``, ``n ~ N(0, R)``), as OpenVINS's ``initialize_invertible``:
        ``f += H_f⁻¹ r`` is applied by the caller's value; here ``P_ff = H_f⁻¹ (H_x P_xx H_xᵀ + R) H_f⁻ᵀ`` and
        ``P_f· = -H_f⁻¹ H_x P_x·``. ``block.value`` must already hold the corrected value."""
        idx = self._index(blocks)
        k = H_f.shape[0]
        Hf_inv = np.linalg.inv(H_f)
        PH = self.P[:, idx] @ H_x.T                                  # (dim, k)
        Rm = np.eye(k) * R if np.ndim(R) == 0 else (np.diag(R) if np.ndim(R) == 1 else np.asarray(R))
        P_ff = Hf_inv @ (H_x @ PH[idx] + Rm) @ Hf_inv.T
        self.add_block(block, 0.5 * (P_ff + P_ff.T), -PH @ Hf_inv.T)

    def change_frame(self, R_z: Array, t: Array, pivot: Array | None = None, sigma_yaw: float = 0.0,
                     sigma_p: float = 0.0) -> None:
        """Move the world frame: ``p' = R_z p + t``, ``R' = R_z R`` for every world-frame block (IMU state,
        clones, global landmarks; velocities rotate), first estimates included, and add the uncertainty of
        the move: a yaw error ``sigma_yaw`` [rad] about ``pivot`` (a point in the new frame, default the
        origin) and a translation error ``sigma_p`` [m] per axis. ``R_z`` is a rotation about z (the gauge
        of a gravity-aligned world), so the body-frame orientation errors are unchanged."""
        R_z = np.asarray(R_z, dtype=float)
        t = np.asarray(t, dtype=float).reshape(3)
        c = np.zeros(3) if pivot is None else np.asarray(pivot, dtype=float).reshape(3)
        ez = np.array([0.0, 0.0, 1.0])
        T = np.eye(self.dim)
        J = np.zeros((self.dim, 4))       # error of the move [δψ, δt]: δθ = Rᵀ e_z δψ, δp = e_z × (p - c) δψ + δt
        for b in self.blocks:
            if not b.in_world:
                continue
            o = b.offset
            if isinstance(b, VectorBlock):
                b.value, b.fej = R_z @ b.value + t, R_z @ b.fej + t
                T[o:o + 3, o:o + 3] = R_z
                J[o:o + 3, 0] = np.cross(ez, b.value - c)
                J[o:o + 3, 1:4] = np.eye(3)
                continue
            b.R, b.p = R_z @ b.R, R_z @ b.p + t
            b.R_fej, b.p_fej = R_z @ b.R_fej, R_z @ b.p_fej + t
            T[o + 3:o + 6, o + 3:o + 6] = R_z
            J[o:o + 3, 0] = b.R.T @ ez
            J[o + 3:o + 6, 0] = np.cross(ez, b.p - c)
            J[o + 3:o + 6, 1:4] = np.eye(3)
            if isinstance(b, ImuState):
                b.v, b.v_fej = R_z @ b.v, R_z @ b.v_fej
                T[o + 6:o + 9, o + 6:o + 9] = R_z
                J[o + 6:o + 9, 0] = np.cross(ez, b.v)
        P = T @ self.P @ T.T + J @ np.diag([sigma_yaw ** 2, sigma_p ** 2, sigma_p ** 2, sigma_p ** 2]) @ J.T
        self.P = 0.5 * (P + P.T)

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
