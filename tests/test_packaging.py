"""Packaging: pyproject.toml names every package of the tree, and the bundled data is the package vio.data."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_pyproject_lists_every_package_and_maps_data():
    tomllib = pytest.importorskip("tomllib")
    st = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    on_disk = {".".join(p.parent.relative_to(ROOT).parts) for top in ("vio", "backend", "frontend")
               for p in (ROOT / top).rglob("__init__.py")}
    assert set(st["packages"]) == on_disk | {"vio.data"}
    assert st["package-dir"] == {"vio.data": "data"}
    assert (ROOT / "data" / "__init__.py").is_file()


def test_bundled_data_is_read_through_the_package():
    data = resources.files("vio.data")
    for name in ("euroc-mono", "euroc-stereo", "tumvi-stereo", "sim"):
        assert (data / "presets" / f"{name}.yaml").is_file()
    for rel in ("trajectories/euroc_V1_02_medium_40s.txt", "imu/euroc_v101_vibration.csv",
                "rigs/tumvi-512-camchain.yaml", "rigs/tumvi-512-imu.yaml", "README.md"):
        f = data
        for part in rel.split("/"):
            f = f / part
        assert f.is_file(), rel
    # every file of data/ is one the package ships (package-data globs) and the README describes
    shipped = {p.relative_to(ROOT / "data").as_posix() for p in (ROOT / "data").rglob("*") if p.is_file()}
    shipped -= {p for p in shipped if "__pycache__" in p}
    readme = (ROOT / "data" / "README.md").read_text()
    for rel in shipped - {"README.md"}:
        assert rel.endswith((".yaml", ".csv", ".txt", ".py")), rel
        assert Path(rel).name in readme, rel
