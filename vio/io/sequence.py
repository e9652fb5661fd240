"""Open a recorded sequence: :func:`open_sequence` picks the reader from what the path is.

* a folder with ``mav0/`` (or the ``mav0`` folder itself): an ASL (EuRoC / TUM-VI) sequence,
  :class:`vio.io.asl.AslSequence`;
* a ``.bag`` file (ROS 1), a ``.db3`` / ``.mcap`` file or a ROS 2 bag folder (``metadata.yaml``):
  :class:`vio.io.bag.BagSequence`.

Both are a :class:`vio.io.sequence_base.Sequence` (one time-ordered stream of IMU samples and camera frames;
its module states the policies for missing and corrupt images and IMU gaps).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from vio.errors import InputError
from vio.io.asl import AslSequence
from vio.io.bag import BagSequence
from vio.io.sequence_base import Sequence
from vio.trajectory import BAG_SUFFIXES


def open_sequence(path: str | Path, cameras: list[int] | None = None, **opts: Any) -> Sequence:
    """Open an ASL folder or a ROS 1 / ROS 2 bag (see the module docstring).

    ``cameras``: ``[0]``, ``[0, 1]`` or None (every camera found). Options (all keyword):

    * ``calib``: a :class:`Calibration`, an ASL folder or a Kalibr camchain file (overrides the sequence's own);
    * ``imu_calib``: Kalibr ``imu.yaml`` to go with a camchain;
    * ``groundtruth``: a trajectory file (any format :func:`vio.trajectory.read_trajectory` reads), or False
      to ignore the folder's own ground truth;
    * ``stereo_tolerance_ns`` (0), ``missing_images`` (``"error"`` or ``"skip"``), ``max_imu_gap_s`` (None),
      ``imu_duplicates`` (``"error"``, or ``"drop"``: repeated IMU timestamps are dropped with a warning),
      ``check_image_size`` (True: the first image of each camera must match the calibration);
    * bags only: ``image_topics`` (``{cam_id: topic}`` or a list), ``imu_topic``, ``require_calib`` (True).
    """
    p = Path(path)
    if not p.exists():
        raise InputError("sequence not found (expected an ASL folder with mav0/, a .bag, .db3 or .mcap)", file=p)
    if p.is_dir():
        if (p / "mav0").is_dir() or p.name == "mav0" or (p / "cam0").is_dir() or (p / "imu0").is_dir():
            return AslSequence(p, cameras, **opts)
        if (p / "metadata.yaml").exists() or any(p.glob("*.db3")) or any(p.glob("*.mcap")):
            return BagSequence(p, cameras, **opts)
        raise InputError("folder is neither an ASL sequence (mav0/cam0, mav0/imu0) nor a ROS 2 bag "
                         "(metadata.yaml)", file=p)
    if p.suffix.lower() in BAG_SUFFIXES:
        return BagSequence(p, cameras, **opts)
    raise InputError(f"unknown sequence type '{p.suffix}' (expected an ASL folder, .bag, .db3 or .mcap)", file=p)


__all__ = ["Sequence", "open_sequence"]
