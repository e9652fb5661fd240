"""The pipeline's front end: the KLT tracker with the gyro readings it takes along with the next frame.

:meth:`FrontEnd.ahead` tracks the frames of a stream in a thread (:class:`vio.io.prefetch.Prefetcher`), a few
frames ahead of the consumer, so that on two cores the tracking of the next frames overlaps the back end of this
one: OpenCV's optical flow, detection and pyramids release the GIL. The tracker sees the same frames and gyro
readings in the same order as when it runs in the loop, and its tracks are copies, so the results are the same.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np

from vio.calib import Calibration
from vio.types import CameraFrame, FrameTracks, ImuData, ImuSample

#: An item of :meth:`FrontEnd.ahead`: the stream's item, and for a frame its tracks and the tracking time [s].
Tracked = tuple[Any, FrameTracks | None, float]


class FrontEnd:
    """``Tracker`` (``frontend``) plus the gyro readings since the last frame (the tracker predicts the features'
    motion with them)."""

    def __init__(self, calib: Calibration, config: Any) -> None:
        from frontend import Tracker

        self.tracker = Tracker(calib, config)
        self._gyro_t: list[int] = []
        self._gyro: list[np.ndarray] = []

    def feed_imu(self, sample: ImuSample) -> None:
        self._gyro_t.append(sample.t_ns)
        self._gyro.append(sample.gyro)

    def track(self, frame: CameraFrame) -> FrameTracks:
        """The tracks of ``frame``, with the gyro readings fed since the previous frame."""
        return self.tracker.track(frame, self._take_gyro())

    def _take_gyro(self) -> ImuData | None:
        if not self._gyro_t:
            return None
        d = ImuData(np.array(self._gyro_t, dtype=np.int64), np.array(self._gyro), np.zeros((len(self._gyro), 3)))
        # keep the last sample: the next interval starts from it
        self._gyro_t, self._gyro = self._gyro_t[-1:], self._gyro[-1:]
        return d

    def tracked(self, events: Iterable[Any]) -> Iterator[Tracked]:
        """The stream with each frame's tracks (IMU samples fed on the way; other items passed through)."""
        for item in events:
            if isinstance(item, ImuSample):
                self.feed_imu(item)
            elif isinstance(item, CameraFrame):
                t0 = time.perf_counter()
                tracks = self.track(item)
                yield item, tracks, time.perf_counter() - t0
                continue
            yield item, None, 0.0

    def ahead(self, events: Iterable[Any], depth: int = 2) -> Any:
        """:meth:`tracked` in a thread, at most ``depth`` frames ahead (a :class:`vio.io.prefetch.Prefetcher`:
        close it, or use it in a ``with`` block). Nothing else may feed this front end meanwhile
        (:meth:`vio.pipeline.Pipeline.track_ahead` sees to it)."""
        from vio.io.prefetch import Prefetcher

        return Prefetcher(self.tracked(events), depth=depth, batch_until=_is_frame_item, name="vio-front-end")


def _is_frame_item(item: Tracked) -> bool:
    return item[1] is not None
