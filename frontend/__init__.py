"""OpenCV feature-tracking front end: images -> :class:`vio.types.FrameTracks`. Knows nothing of filters.

``Tracker(calib, TrackerConfig())`` turns :class:`vio.types.CameraFrame`s (plus the gyroscope samples
between frames) into tracks: grid FAST / Shi-Tomasi detection, pyramidal LK with a forward-backward
check and gyro prediction, RANSAC (2-point with the gyro rotation, or fundamental / essential matrix),
left-right stereo matching with an epipolar check. See docs/frontend.md.
"""

from frontend.config import TrackerConfig
from frontend.tracker import Tracker

__all__ = ["Tracker", "TrackerConfig"]
