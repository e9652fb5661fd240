"""Which image pairs to match: stereo pairs, sequential neighbours, loop closures.

Images are numbered ``0..n-1`` in time order (the keyframes of a reference); a pair is
``((i, cam_a), (j, cam_b))``. Loop-closing pairs come from image retrieval
(:mod:`vio.reference.retrieval`, passed in as ``loops``); the older alternatives stay available:
offsets ``2^k`` ahead (``quadratic``) and all pairs among evenly spaced images (``loop_keyframes``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

Pair = tuple[tuple[int, int], tuple[int, int]]


@dataclass(frozen=True)
class PairOptions:
    overlap: int = 5                 #: every image is matched with its next ``overlap`` images ...
    quadratic: bool = False          #: ... and with the images ``2^k`` ahead beyond that
    retrieval: int = 3               #: loop pairs: each image's N most similar images (bag of words; 0: none)
    loop_keyframes: int = 0          #: at most this many evenly spaced images matched exhaustively (0: none)
    loop_min_gap: int = 0            #: loop pairs closer than this (in images) are skipped; 0: overlap + 1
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


def make_pairs(n: int, cam_ids: Sequence[int], opts: PairOptions = PairOptions(),
               loops: Sequence[tuple[int, int]] = ()) -> list[Pair]:
    """All pairs to match for ``n`` images seen by ``cam_ids`` (sorted, no duplicates); ``loops`` adds
    first-camera pairs ``(i, j)`` (retrieval candidates)."""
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
    for i, j in loops:
        if i != j and 0 <= i < n and 0 <= j < n:
            out.add(((min(i, j), cams[0]), (max(i, j), cams[0])))
    return sorted(out)
