"""Where the benchmarks' data lives: the checkout and the shared data folder beside it (see its README: the
ground truths of the EuRoC, TUM-VI and UZH-FPV sequences, short real slices, evo's test data)."""

from __future__ import annotations

from pathlib import Path

from vio.errors import InputError

#: The checkout this package was imported from (benchmarks run from a checkout).
REPO = Path(__file__).resolve().parents[2]
#: The shared data folder beside the checkout.
SHARED_DATA = REPO.parent / "shared" / "data"
EUROC_GT = SHARED_DATA / "groundtruth" / "euroc_mav"


def shared_path(*parts: str) -> Path:
    """A file or folder of the shared data; :class:`InputError` naming it when it is not there."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        raise InputError("not found (the shared data folder is expected beside the checkout)", file=p)
    return p
