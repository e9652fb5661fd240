"""OpenCV feature-tracking front end: images -> :class:`vio.types.FrameTracks`. Knows nothing of filters.

``Tracker(calib, TrackerConfig())`` turns :class:`vio.types.CameraFrame`s (plus the gyroscope samples
between frames) into tracks: grid FAST / Shi-Tomasi detection, pyramidal LK with a forward-backward
check and gyro prediction, RANSAC (2-point with the gyro rotation, or fundamental / essential matrix),
left-right stereo matching with an epipolar check. See docs/frontend.md.
"""

from __future__ import annotations

from typing import Any

from frontend.config import TrackerConfig

__all__ = ["Tracker", "TrackerConfig"]


def __getattr__(name: str) -> Any:
    """``Tracker`` is imported on first use, so that ``frontend.config`` (options only) loads without OpenCV."""
    if name == "Tracker":
        from frontend.tracker import Tracker

        return Tracker
    raise AttributeError(f"module 'frontend' has no attribute {name!r}")
