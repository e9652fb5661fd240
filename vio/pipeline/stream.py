"""The streaming pipeline: IMU samples and camera frames in, one :class:`FrameResult` per frame out.

Per frame: the front end (``frontend.Tracker``, or the external tracks of that frame) -> the back end
(``backend.estimator.Estimator``, or ``backend.aiding.AidedEstimator`` when the sequence has aiding data) ->
the failure policy (divergence, tracking loss, no initialisation, IMU gaps) -> the events of the frame.

The IMU stream is watched, so that the back end never sees a frame the IMU does not reach: a frame more than
``pipeline.max_imu_gap_s`` after the last IMU sample is an IMU gap (or the end of the IMU): one ``imu_gap``
event, and the filter is reset — it never propagates across the gap and starts again from the samples after
it. A shorter dropout (frames more than :data:`IMU_LAG_S` behind the IMU) keeps those frames from the back end,
which bridges the dropout at the next frame (one warning when the IMU resumes). Frames before the first IMU
sample are tracked but not given to the back end (one ``imu_late`` event says how late the IMU starts).
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from dataclasses import replace as _replace
from typing import Any

import numpy as np

from vio.calib import Calibration
from vio.config import VioConfig, load_config
from vio.errors import EstimationError
from vio.io.aiding import AidingData, PositionFix, RangeMeasurement
from vio.types import CameraFrame, Estimate, Event, FrameChange, FrameTracks, ImuSample

from .front import FrontEnd

log = logging.getLogger(__name__)

#: Event kinds logged at INFO (the others are warnings).
INFO_EVENTS = ("initialised", "aligned")
#: A frame is given to the back end when the IMU reaches within this many seconds of it (a sample period
#: or a few of jitter); further behind, the IMU has a dropout (bridged when it ends within max_imu_gap_s).
IMU_LAG_S = 0.1


@dataclass
class FrameResult:
    """What the pipeline produced for one camera frame."""

    t_ns: int
    frame_index: int
    tracks: FrameTracks
    estimate: Estimate | None
    feature_status: dict[int, str]
    timing: dict[str, float]
    #: the events of this frame (the pipeline's and the back end's), oldest first. A :class:`FrameChange` among
    #: them moved the poses given *before* this frame (``estimate`` is already in the new frame).
    events: list[Event] = field(default_factory=list)

    @property
    def frame_changes(self) -> list[FrameChange]:
        return [e for e in self.events if isinstance(e, FrameChange)]


class Pipeline:
    """Streaming pipeline: ``feed(ImuSample | CameraFrame | PositionFix | RangeMeasurement)``; frames return a
    :class:`FrameResult`.

    ``calib`` must hold the cameras to use (``Calibration.mono()`` for a mono run). ``tracks_source``: external
    tracks (in frame order) instead of the front end. ``aiding``: the sequence's :class:`AidingData`; with fixes
    or ranges (and ``pipeline.use_aiding``) the back end is an ``AidedEstimator``, which aligns itself to the
    aiding frame (``aiding.auto_align``) and reports it as a :class:`FrameChange` event.
    """

    def __init__(self, calib: Calibration, config: VioConfig | None = None,
                 tracks_source: Iterable[FrameTracks] | None = None, aiding: AidingData | None = None) -> None:
        self.calib = calib
        self.config = config or load_config(None)
        #: the front end (None with external tracks)
        self.front: FrontEnd | None = None
        if tracks_source is None:
            # our KLT front end: resolve the auto (-1) SLAM track-model options for its drifting tracks
            self.config = _replace(self.config, backend=self.config.backend.for_klt_front_end())
            self.front = FrontEnd(calib, self.config.frontend)
        else:   # another front end's tracks: resolve the auto (-1) SLAM landmarks for them
            self.config = _replace(self.config, backend=self.config.backend.for_external_tracks())
        self._front_ahead = False
        self._external = iter(tracks_source) if tracks_source is not None else None
        self._pending_external: FrameTracks | None = None
        has_aiding = aiding is not None and bool(aiding.fixes or aiding.ranges)
        #: the aiding data the back end uses (None: a plain estimator)
        self.aiding = aiding if has_aiding and self.config.pipeline.use_aiding else None
        self.estimator = self._new_estimator()
        self._imu_history: deque[ImuSample] = deque(maxlen=4000)
        self.events: list[Event] = []
        self._frame_events: list[Event] = []
        self.initialised_at_ns: int | None = None
        self._first_frame_ns: int | None = None
        self._last_frame_ns: int | None = None
        self._low_tracks_since: int | None = None
        self.resets = 0
        self._imu_last_ns: int | None = None
        self._in_imu_gap = False
        self._frames_before_imu = 0
        self._frames_waiting = 0

    @property
    def uses_images(self) -> bool:
        """Whether the frames' images are used (the front end runs; external tracks need none)."""
        return self.front is not None

    @property
    def tracker(self) -> Any:
        """The front end's ``frontend.Tracker`` (None with external tracks)."""
        return None if self.front is None else self.front.tracker

    def track_ahead(self, events: Iterable[Any], depth: int = 2) -> Any:
        """Track the frames of ``events`` in a thread, up to ``depth`` frames ahead (:meth:`FrontEnd.ahead`: the
        same tracks as in the loop): iterate over the ``(item, tracks, tracking_s)`` it yields and give each item
        to :meth:`feed_imu`, :meth:`feed_aiding` or, with its tracks, :meth:`feed_frame`. Close it at the end."""
        if self.front is None:
            raise ValueError("track_ahead() needs the front end (the pipeline has external tracks)")
        self._front_ahead = True
        return self.front.ahead(events, depth)

    def _new_estimator(self, carry_from: Any = None) -> Any:
        """A new back end (``carry_from``: the one it replaces after a reset; an aided one continues its counts)."""
        if self.aiding is None:
            from backend.estimator import Estimator

            return Estimator(self.calib, self.config.backend)
        from backend.aiding import AidedEstimator

        return AidedEstimator.for_data(self.calib, self.config.backend, self.config.aiding, self.aiding,
                                       carry_from=carry_from)

    # -- input -------------------------------------------------------------------------------------
    def feed(self, item: Any) -> FrameResult | None:
        """An ``ImuSample``, a ``CameraFrame``, or an aiding ``PositionFix`` / ``RangeMeasurement`` (give those
        once the stream time passes their arrival time)."""
        if isinstance(item, ImuSample):
            self.feed_imu(item)
            return None
        if isinstance(item, (PositionFix, RangeMeasurement)):
            self.feed_aiding(item)
            return None
        return self.feed_frame(item)

    def feed_imu(self, sample: ImuSample) -> None:
        self._watch_imu(int(sample.t_ns))
        self.estimator.feed_imu(sample)
        self._imu_history.append(sample)
        if self.front is not None and not self._front_ahead:   # the gyro readings go with the next frame
            self.front.feed_imu(sample)

    def feed_aiding(self, m: PositionFix | RangeMeasurement) -> str:
        """An aiding measurement (in arrival order): the back end's status for it (``"ignored"`` without aiding,
        ``"error"`` when the back end cannot use it)."""
        if self.aiding is None:
            return "ignored"
        try:
            return self.estimator.feed_aiding(m)
        except EstimationError as e:
            log.warning("aiding measurement at t=%.3f s not used: %s", m.t_ns * 1e-9, e)
            return "error"

    def feed_frame(self, frame: CameraFrame, tracks: FrameTracks | None = None, tracking_s: float = 0.0
                   ) -> FrameResult:
        """One frame through the front end and the back end; ``tracks``: the frame's tracks made already
        (:meth:`track_ahead`, which took ``tracking_s``), the front end is then skipped. ``timing``: seconds of
        tracking, propagation, update and their total."""
        t0 = time.perf_counter()
        if self._first_frame_ns is None:
            self._first_frame_ns = frame.t_ns
        self._last_frame_ns = frame.t_ns
        if tracks is None:
            tracks = self._track(frame)
            tracking_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        to_backend = self._imu_covers(frame.t_ns)
        estimate = self._update_backend(tracks) if to_backend else None
        t2 = time.perf_counter()
        bt = self.estimator.timing if to_backend else {}
        timing = {"tracking_s": tracking_s, "propagation_s": float(bt.get("propagation", 0.0)),
                  "update_s": float(bt.get("update", t2 - t1)), "total_s": tracking_s + t2 - t1}
        status = self.estimator.last_feature_status() if to_backend else {}
        self._watch(frame.t_ns, tracks, estimate)
        events, self._frame_events = self._frame_events, []
        return FrameResult(frame.t_ns, frame.index, tracks, estimate, status, timing, events)

    def _track(self, frame: CameraFrame) -> FrameTracks:
        if self.front is not None:
            if self._front_ahead:
                raise ValueError("the front end runs ahead (track_ahead): give feed_frame the frame's tracks")
            return self.front.track(frame)
        return self._next_external(frame.t_ns)

    def _next_external(self, t_ns: int) -> FrameTracks:
        """The external tracks of frame time ``t_ns`` (empty when the file has none for it)."""
        while True:
            if self._pending_external is None:
                self._pending_external = next(self._external, None)
            ft = self._pending_external
            if ft is None or ft.t_ns > t_ns:
                return FrameTracks(t_ns, {})
            self._pending_external = None
            if ft.t_ns == t_ns:
                return ft

    # -- the IMU stream ----------------------------------------------------------------------------
    def _watch_imu(self, t_ns: int) -> None:
        """Before a sample reaches the back end: the first one (late IMU), or the first after a gap or dropout."""
        last, self._imu_last_ns = self._imu_last_ns, t_ns
        if last is None:
            if self._frames_before_imu:
                self._event(t_ns, "imu_late", f"the IMU starts {(t_ns - self._first_frame_ns) * 1e-9:.3f} s after "
                            f"the first image: the {self._frames_before_imu} frame(s) before it have no estimate")
            return
        gap_s = (t_ns - last) * 1e-9
        if gap_s > self.config.pipeline.max_imu_gap_s:
            if self._in_imu_gap:
                log.info("t=%.3f s: the IMU resumes after %.3f s without samples", t_ns * 1e-9, gap_s)
            else:   # no frame fell into the gap
                self._imu_gap(t_ns, f"no IMU sample for {gap_s:.3f} s, from t={last * 1e-9:.3f} s to "
                                    f"t={t_ns * 1e-9:.3f} s")
        elif self._frames_waiting:
            log.info("t=%.3f s: IMU dropout of %.3f s: %d frame(s) without IMU not given to the filter, which "
                     "bridges the dropout (shorter than pipeline.max_imu_gap_s)", t_ns * 1e-9, gap_s,
                        self._frames_waiting)
        self._in_imu_gap = False
        self._frames_waiting = 0

    def _imu_covers(self, t_frame_ns: int) -> bool:
        """Whether the back end may take this frame: the IMU has started and reaches the frame (within
        :data:`IMU_LAG_S`); a frame further behind waits for nothing and is not given to it, and one more than
        ``max_imu_gap_s`` behind starts an IMU gap."""
        if self._imu_last_ns is None:
            self._frames_before_imu += 1
            return False
        lag_s = (t_frame_ns - self._imu_last_ns) * 1e-9
        limit = self.config.pipeline.max_imu_gap_s
        if lag_s <= min(IMU_LAG_S, limit):
            return True
        if lag_s <= limit:
            self._frames_waiting += 1
        elif not self._in_imu_gap:
            self._in_imu_gap = True
            self._imu_gap(t_frame_ns, f"no IMU sample since t={self._imu_last_ns * 1e-9:.3f} s, {lag_s:.3f} s "
                                      f"before the frame at t={t_frame_ns * 1e-9:.3f} s")
        return False

    def _imu_gap(self, t_ns: int, what: str) -> None:
        """One ``imu_gap`` event, and a new filter that starts from the samples after the gap."""
        limit = self.config.pipeline.max_imu_gap_s
        if self.estimator.initialized:
            self.resets += 1
            then = "the filter is reset and starts again from the IMU samples after the gap"
        else:
            then = "the initialisation starts again from the IMU samples after the gap"
        self._event(t_ns, "imu_gap", f"{what} (more than pipeline.max_imu_gap_s = {limit:g} s): {then}")
        self._imu_history.clear()
        self._frames_waiting = 0
        self._restart(t_ns, replay=False)

    # -- back end, failure policy ------------------------------------------------------------------
    def _update_backend(self, tracks: FrameTracks) -> Estimate | None:
        try:
            est = self.estimator.feed_tracks(tracks)
        except EstimationError as e:
            self._take_backend_events()
            self._event(tracks.t_ns, "diverged", str(e))
            if self.config.pipeline.on_failure == "stop":
                raise
            self.reset(tracks.t_ns, f"filter diverged: {e}")
            return None
        self._take_backend_events()
        if est is not None and not np.all(np.isfinite(est.p_IinG)):
            msg = "non-finite position estimate"
            self._event(tracks.t_ns, "diverged", msg)
            if self.config.pipeline.on_failure == "stop":
                raise EstimationError(msg, t_ns=tracks.t_ns)
            self.reset(tracks.t_ns, msg)
            return None
        if est is not None and self.initialised_at_ns is None:
            self.initialised_at_ns = tracks.t_ns
            self._event(tracks.t_ns, "initialised", "filter initialised")
        return est

    def _watch(self, t_ns: int, tracks: FrameTracks, estimate: Estimate | None) -> None:
        opts = self.config.pipeline
        if estimate is None and self.initialised_at_ns is None and opts.max_init_s > 0:
            if (t_ns - (self._first_frame_ns or t_ns)) * 1e-9 > opts.max_init_s:
                msg = (f"the filter could not initialise within {opts.max_init_s:g} s "
                       "(static initialisation needs the device to stand still for a moment)")
                self._event(t_ns, "not_initialised", msg)
                raise EstimationError(msg, t_ns=t_ns)
        n = tracks.num_features
        if n < opts.min_tracks:
            if self._low_tracks_since is None:
                self._low_tracks_since = t_ns
            elif (t_ns - self._low_tracks_since) * 1e-9 > opts.max_lost_s:
                msg = f"tracking lost: fewer than {opts.min_tracks} features for {opts.max_lost_s:g} s"
                self._event(t_ns, "tracking_lost", msg)
                self._low_tracks_since = None
                if opts.on_failure == "stop":
                    raise EstimationError(msg, t_ns=t_ns)
                # The filter keeps propagating on the IMU; it is reset only if it diverges.
        else:
            self._low_tracks_since = None

    def reset(self, t_ns: int, why: str) -> None:
        """Start a new filter (it re-initialises from the IMU data up to ``t_ns`` and the following)."""
        self.resets += 1
        self._event(t_ns, "reset", why)
        self._restart(t_ns, replay=True)

    def _restart(self, t_ns: int, replay: bool) -> None:
        self._take_backend_events()
        self.estimator = self._new_estimator(carry_from=self.estimator)
        if replay:
            for s in self._imu_history:
                if s.t_ns <= t_ns:
                    self.estimator.feed_imu(s)
        self.initialised_at_ns = None
        self._first_frame_ns = t_ns

    def finish(self) -> Event | None:
        """The end of the stream: when the filter never initialised, a ``not_initialised`` event that says why
        (returned; None otherwise)."""
        if self.initialised_at_ns is not None or any(e.kind == "initialised" for e in self.events):
            return None
        t = self._last_frame_ns if self._last_frame_ns is not None else (self._imu_last_ns or 0)
        self._event(t, "not_initialised", self._why_not_initialised())
        return self.events[-1]

    def _why_not_initialised(self) -> str:
        b = self.config.backend
        if self._first_frame_ns is None:
            return "the filter never initialised: no camera frame reached it"
        if self._imu_last_ns is None:
            return "the filter never initialised: no IMU sample reached it"
        span = (self._last_frame_ns - self._first_frame_ns) * 1e-9
        static = (f"static initialisation needs {b.init.window_s:g} s of still IMU before a frame "
                  "(backend.init.window_s)")
        dyn = (f"dynamic initialisation {b.dynamic_init.min_window_s:g} s of frames in motion "
               "(backend.dynamic_init.min_window_s)" if b.dynamic_init.enabled else "dynamic initialisation is off")
        need = min(b.init.window_s, b.dynamic_init.min_window_s if b.dynamic_init.enabled else np.inf)
        if span < need:
            return (f"the filter never initialised: the sequence is too short, {span:.2f} s of frames, but {static} "
                    f"and {dyn}")
        last = self.estimator.summary().get("dynamic_init_last_attempt", {}).get("reason")
        return (f"the filter never initialised in {span:.2f} s of frames: {static} (the device moved) and "
                f"{dyn}" + (f"; the last dynamic attempt: {last}" if last else ""))

    # -- events ------------------------------------------------------------------------------------
    def _event(self, t_ns: int, kind: str, message: str) -> None:
        self._record(Event(int(t_ns), kind, message))

    def _record(self, ev: Event) -> None:
        self.events.append(ev)
        self._frame_events.append(ev)
        log.log(logging.INFO if ev.kind in INFO_EVENTS else logging.WARNING, "t=%.3f s: %s", ev.t_ns * 1e-9,
                ev.message)

    def _take_backend_events(self) -> None:
        for ev in self.estimator.take_events():
            self._record(ev)

    # -- what the back end knows -------------------------------------------------------------------
    def predict(self, t_ns: int) -> Estimate | None:
        """The pose at ``t_ns`` propagated from the latest estimate (None before initialisation)."""
        if self.initialised_at_ns is None:
            return None
        try:
            return self.estimator.predict(t_ns)
        except EstimationError:
            return None

    def predict_many(self, t_ns: list[int] | np.ndarray) -> list[Estimate]:
        """The poses of :meth:`predict` at each of ``t_ns`` (time, orientation, position, velocity, biases; no
        covariance), in one pass (``Estimator.predict_many``); the times with no prediction are left out."""
        if self.initialised_at_ns is None or len(t_ns) == 0:
            return []
        try:
            t, q, p, v = self.estimator.predict_many(np.asarray(t_ns, dtype=np.int64))
        except EstimationError:
            return [e for e in map(self.predict, t_ns) if e is not None]
        imu = self.estimator.sm.imu
        return [Estimate(t_k, q[k], p[k], v[k], imu.bg.copy(), imu.ba.copy(), None, {"predicted": True})
                for k, t_k in enumerate(t.tolist())]

    def landmarks(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(ids, p_FinG (L, 3))`` of the SLAM landmarks in the state, None when SLAM landmarks are off."""
        return self.estimator.landmarks()

    def calibration_estimate(self) -> dict | None:
        """The online-calibration estimate, None when not estimated or not initialised."""
        return self.estimator.calibration_estimate()

    def noise_estimate(self) -> dict[str, float]:
        """The IMU and pixel noise the back end uses now (identified and adapted)."""
        return self.estimator.noise_estimate()

    def summary(self) -> dict:
        """The back end's figures for ``summary.json`` (SLAM landmarks, aiding counts and alignments, ...)."""
        return self.estimator.summary()
