"""Shared set-up: one BLAS thread per test process, the shared data folder (tests that need it skip when it
is absent), shared fixtures.

The filter's matrices are small (tens to a few hundred rows): a second BLAS thread does not speed them up,
and with two xdist workers on two cores each worker's extra thread competes with the other worker (OpenBLAS
threads busy-wait), which makes the estimator tests several times slower. ``vio`` itself sets the same limit
(vio/cli), so the tests run the code as the command does. The environment variables reach subprocesses and
libraries loaded later; threadpoolctl limits those already loaded.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from vio.bench.paths import SHARED_DATA  # noqa: E402

threadpool_limits(limits=1, user_api="blas")


def default_sigint() -> None:
    """``preexec_fn`` of a subprocess that a test interrupts with SIGINT: Ctrl-C's default action even when the
    test run itself was started with SIGINT ignored (a background job of a shell: ``./dev test &``, which the
    child would inherit, and Python would then not raise KeyboardInterrupt)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


def shared_path(*parts: str) -> Path:
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"shared data not available: {p}")
    return p


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
