"""Shared fixtures: the shared data folder (tests that need it skip when it is absent)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vio.bench.paths import SHARED_DATA


def shared_path(*parts: str) -> Path:
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"shared data not available: {p}")
    return p


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
