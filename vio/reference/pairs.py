"""Which image pairs to match: stereo pairs, sequential neighbours (linear + quadratic), loop closures.

Frames are numbered ``0..n-1`` in time order; a pair is ``((frame_i, cam_a), (frame_j, cam_b))``.
Without a vocabulary tree (none is available offline), loop-closing pairs are the exhaustive pairs
among evenly spaced keyframes, which stays cheap because the keyframe count is capped.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

Pair = tuple[tuple[int, int], tuple[int, int]]


@dataclass(frozen=True)
class PairOptions:
    overlap: int = 5                 #: every frame is matched with its next ``overlap`` frames ...
    quadratic: bool = True           #: ... and with the frames ``2^k`` ahead beyond that
    loop_keyframes: int = 30         #: at most this many keyframes matched exhaustively (0: no loops)
    loop_min_gap: int = 0            #: keyframe pairs closer than this (in frames) are skipped; 0: overlap
    stereo: bool = True              #: match the cameras of one frame with each other
    all_cameras_temporal: bool = False  #: sequential pairs for every camera (default: only the first)


def sequential_offsets(n: int, overlap: int, quadratic: bool) -> list[int]:
    """Frame offsets ``j - i`` to match: ``1..overlap`` plus ``2^k > overlap`` below ``n``."""
    offs = set(range(1, max(overlap, 0) + 1))
    if quadratic:
        k = 1
        while k < n:
            if k > overlap:
                offs.add(k)
            k *= 2
    return sorted(o for o in offs if o < n)


def keyframes(n: int, max_keyframes: int) -> list[int]:
    """Evenly spaced frame indices (at most ``max_keyframes``, including the first and last frame)."""
    if max_keyframes <= 1 or n <= 1:
        return [0] if n and max_keyframes >= 1 else []
    m = min(n, max_keyframes)
    return sorted({round(i * (n - 1) / (m - 1)) for i in range(m)})


def make_pairs(n: int, cam_ids: Sequence[int], opts: PairOptions = PairOptions()) -> list[Pair]:
    """All pairs to match for ``n`` frames seen by ``cam_ids`` (sorted, no duplicates)."""
    cams = sorted(cam_ids)
    out: set[Pair] = set()
    if opts.stereo and len(cams) > 1:
        for i in range(n):
            for a in range(len(cams)):
                for b in range(a + 1, len(cams)):
                    out.add(((i, cams[a]), (i, cams[b])))
    temporal = cams if opts.all_cameras_temporal else cams[:1]
    for d in sequential_offsets(n, opts.overlap, opts.quadratic):
        for i in range(n - d):
            for c in temporal:
                out.add(((i, c), (i + d, c)))
    if opts.loop_keyframes > 1:
        gap = opts.loop_min_gap or opts.overlap + 1
        kf = keyframes(n, opts.loop_keyframes)
        for a in range(len(kf)):
            for b in range(a + 1, len(kf)):
                if kf[b] - kf[a] >= gap:
                    out.add(((kf[a], cams[0]), (kf[b], cams[0])))
    return sorted(out)
