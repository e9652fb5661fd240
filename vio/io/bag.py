"""ROS 1 ``.bag`` and ROS 2 (``.db3`` / ``.mcap`` file or bag folder) sequences via ``rosbags`` (no ROS install).

Messages read: ``sensor_msgs/Image`` (mono8, mono16, 8UC1, 16UC1, bgr8, rgb8, bgra8, rgba8, bayer_*8),
``sensor_msgs/CompressedImage`` (PNG / JPEG) and ``sensor_msgs/Imu``. Times are the message header stamps
(not the recording times). Topics:

* ``image_topics={0: "/cam0/image_raw", 1: ...}`` (or a list, index = camera id) and ``imu_topic=`` choose them;
* otherwise a Kalibr camchain given as ``calib`` supplies its ``rostopic`` entries;
* otherwise they are auto-detected: every image topic gets the camera id in its name (``cam0``, ``left`` -> 0,
  ``right`` -> 1) or its rank in sorted order; a raw ``Image`` topic wins over a ``CompressedImage`` topic of
  the same camera; exactly one ``Imu`` topic must exist (or one containing ``imu0``).

Calibration: ``calib=`` (a :class:`~vio.calib.Calibration`, a Kalibr camchain, an ASL folder) or a
``*camchain*.yaml`` beside the bag (with its ``*imu*.yaml``). Without one, :class:`InputError` unless
``require_calib=False`` (then ``calib`` is None; ``vio info`` uses this).

:func:`write_bag` writes a sequence into a bag (ASL -> ROS 1 / ROS 2 conversion; the tests' round trip).
"""

from __future__ import annotations

import logging
import re
import struct
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vio.calib import Calibration
from vio.errors import InputError
from vio.io.images import CorruptImageError, decode_image
from vio.io.sequence_base import Sequence, check_imu, drop_duplicate_times, match_stereo, report_unmatched
from vio.trajectory import Trajectory, read_trajectory
from vio.types import CameraFrame, ImuData

log = logging.getLogger(__name__)

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
IMU = "sensor_msgs/msg/Imu"


def _reader(path: Path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    is1 = path.suffix.lower() == ".bag"
    store = get_typestore(Stores.ROS1_NOETIC if is1 else Stores.ROS2_HUMBLE)
    return AnyReader([path], default_typestore=store)


def _open_reader(path: Path):
    reader = _reader(path)
    try:
        reader.open()
    except Exception as e:  # rosbags raises many types for a broken file: report them all the same way
        raise InputError(f"cannot open bag: {type(e).__name__}: {e}", file=path) from None
    return reader


def _messages(reader: Any, path: Path, **kw: Any) -> Iterator[tuple[Any, int, bytes]]:
    """``reader.messages(**kw)`` with read errors of a damaged bag turned into :class:`InputError`."""
    it = reader.messages(**kw)
    n = 0
    while True:
        try:
            item = next(it)
        except StopIteration:
            return
        except Exception as e:  # rosbags raises ReaderError, struct.error, sqlite3 errors, ... for damaged data
            raise InputError(f"damaged bag: cannot read message {n + 1}: {type(e).__name__}: {e}",
                             file=path) from None
        n += 1
        yield item


_IMU_BODY = struct.Struct("<37d")  # orientation 4, its covariance 9, ω 3, covariance 9, a 3, covariance 9


def imu_from_raw(raw: bytes | memoryview, ros1: bool) -> tuple[int, tuple[float, ...]] | None:
    """Fast path for ``sensor_msgs/Imu``: ``(stamp_ns, (ωx, ωy, ωz, ax, ay, az))`` parsed from the serialized
    bytes (ROS 1 or little-endian CDR), or None when the bytes are not exactly that layout (then the caller
    deserializes with rosbags)."""
    n = len(raw)
    try:
        if ros1:
            sec, nsec, slen = struct.unpack_from("<III", raw, 4)
            off = 16 + slen
        else:
            if n < 4 or raw[1] != 1:  # CDR_LE encapsulation only
                return None
            sec, nsec, slen = struct.unpack_from("<iII", raw, 4)
            off = 16 + slen
            off = 4 + ((off - 4 + 7) & ~7)  # float64 alignment, relative to the payload
        if off + _IMU_BODY.size != n:
            return None
        v = _IMU_BODY.unpack_from(raw, off)
    except struct.error:
        return None
    return sec * 1_000_000_000 + nsec, (v[13], v[14], v[15], v[25], v[26], v[27])


def _stamp(msg: Any) -> int:
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def image_from_msg(msg: Any, source: str) -> NDArray[np.uint8]:
    """``sensor_msgs/Image`` or ``CompressedImage`` -> uint8 grayscale image."""
    import cv2

    if hasattr(msg, "format"):  # CompressedImage
        return decode_image(np.asarray(msg.data, dtype=np.uint8), source)
    enc = str(msg.encoding).lower()
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    channels = {"mono8": 1, "8uc1": 1, "mono16": 2, "16uc1": 2, "bgr8": 3, "rgb8": 3, "8uc3": 3,
                "bgra8": 4, "rgba8": 4, "8uc4": 4}
    bpp = channels.get(enc, 1 if enc.startswith("bayer_") and enc.endswith("8") else None)
    if bpp is None:
        raise InputError(f"unsupported image encoding '{msg.encoding}' (supported: {', '.join(channels)}, "
                         "bayer_*8)", file=source, field="encoding")
    if h <= 0 or w <= 0 or step < w * bpp or data.size < step * h:
        raise CorruptImageError(f"image message holds {data.size} bytes, {w}x{h} {enc} with step {step} needs "
                                f"{step * h}", file=source)
    rows = data[:step * h].reshape(h, step)
    if enc in ("mono8", "8uc1"):
        return np.ascontiguousarray(rows[:, :w])
    if enc in ("mono16", "16uc1"):
        a = rows[:, :2 * w].copy().view("<u2" if not msg.is_bigendian else ">u2").reshape(h, w)
        return (a >> 8).astype(np.uint8)
    if enc.startswith("bayer_"):
        code = {"bayer_rggb8": cv2.COLOR_BayerBG2GRAY, "bayer_bggr8": cv2.COLOR_BayerRG2GRAY,
                "bayer_gbrg8": cv2.COLOR_BayerGR2GRAY, "bayer_grbg8": cv2.COLOR_BayerGB2GRAY}.get(enc)
        if code is None:
            raise InputError(f"unsupported Bayer pattern '{msg.encoding}'", file=source, field="encoding")
        return cv2.cvtColor(np.ascontiguousarray(rows[:, :w]), code)
    px = np.ascontiguousarray(rows[:, :w * bpp]).reshape(h, w, bpp)
    code = {"bgr8": cv2.COLOR_BGR2GRAY, "8uc3": cv2.COLOR_BGR2GRAY, "rgb8": cv2.COLOR_RGB2GRAY,
            "bgra8": cv2.COLOR_BGRA2GRAY, "8uc4": cv2.COLOR_BGRA2GRAY, "rgba8": cv2.COLOR_RGBA2GRAY}[enc]
    return cv2.cvtColor(px, code)


def _cam_id_from_topic(topic: str) -> int | None:
    m = re.search(r"cam(?:era)?[_/]?(\d+)", topic, re.IGNORECASE)
    if m:
        return int(m.group(1))
    low = topic.lower()
    if "left" in low:
        return 0
    if "right" in low:
        return 1
    return None


def detect_topics(conns: list[Any], source: Path) -> tuple[dict[int, str], str | None]:
    """Auto-detect ``({cam_id: image topic}, imu topic)`` from a bag's connections."""
    img = sorted({(c.topic, c.msgtype) for c in conns if c.msgtype in (IMAGE, COMPRESSED)})
    by_id: dict[int, list[tuple[str, str]]] = {}
    unnamed = []
    for topic, typ in img:
        k = _cam_id_from_topic(topic)
        (unnamed.append((topic, typ)) if k is None else by_id.setdefault(k, []).append((topic, typ)))
    for topic, typ in unnamed:
        k = 0
        while k in by_id:
            k += 1
        by_id[k] = [(topic, typ)]
    cams: dict[int, str] = {}
    for k, cands in by_id.items():
        raw = [t for t, typ in cands if typ == IMAGE]
        pick = raw if raw else [t for t, _ in cands]
        if len(pick) > 1:
            raise InputError(f"several image topics for camera {k}: {pick}; choose with image_topics=",
                             file=source, field="image_topics")
        cams[k] = pick[0]
    imus = sorted({c.topic for c in conns if c.msgtype == IMU})
    imu = None
    if len(imus) == 1:
        imu = imus[0]
    elif len(imus) > 1:
        named = [t for t in imus if "imu0" in t]
        if len(named) != 1:
            raise InputError(f"several IMU topics {imus}; choose with imu_topic=", file=source, field="imu_topic")
        imu = named[0]
    return dict(sorted(cams.items())), imu


class BagSequence(Sequence):
    """A ROS 1 / ROS 2 bag opened by :func:`vio.io.sequence.open_sequence`."""

    def __init__(self, path: str | Path, cameras: list[int] | None = None, *,
                 image_topics: dict[int, str] | list[str] | None = None, imu_topic: str | None = None,
                 calib: Calibration | str | Path | None = None, imu_calib: str | Path | None = None,
                 groundtruth: str | Path | Trajectory | bool | None = None, stereo_tolerance_ns: int = 0,
                 max_imu_gap_s: float | None = None, imu_duplicates: str = "error", check_image_size: bool = True,
                 require_calib: bool = True,
                 missing_images: str = "error", **unknown: Any) -> None:
        if unknown:
            raise InputError(f"unknown option(s) for a bag: {', '.join(sorted(unknown))}", file=path)
        path = Path(path)
        self.format = "ros1" if path.suffix.lower() == ".bag" else "ros2"
        calib_obj, calib_file = _find_calib(path, calib, imu_calib)
        reader = _open_reader(path)
        try:
            conns = list(reader.connections)
            if isinstance(image_topics, (list, tuple)):
                topics = dict(enumerate(image_topics))
            elif isinstance(image_topics, dict):
                topics = {int(k): v for k, v in image_topics.items()}
            elif calib_file is not None and calib_file.is_file():
                from vio.io.calib import topics_from_camchain

                topics = topics_from_camchain(calib_file) or detect_topics(conns, path)[0]
            else:
                topics = detect_topics(conns, path)[0]
            if imu_topic is None:
                imu_topic = detect_topics(conns, path)[1]
            have = {c.topic: c for c in conns}
            if imu_topic is None:
                raise InputError("no sensor_msgs/Imu topic in the bag (topics: "
                                 f"{sorted(have)})", file=path, field="imu_topic")
            if imu_topic not in have or have[imu_topic].msgtype != IMU:
                raise InputError(f"IMU topic '{imu_topic}' not in the bag or not sensor_msgs/Imu "
                                 f"(topics: {sorted(have)})", file=path, field="imu_topic")
            cam_ids = sorted(topics) if cameras is None else [int(k) for k in cameras]
            if not cam_ids:
                raise InputError("no image topic in the bag (sensor_msgs/Image or CompressedImage; topics: "
                                 f"{sorted(have)})", file=path, field="image_topics")
            for k in cam_ids:
                t = topics.get(k)
                if t is None or t not in have or have[t].msgtype not in (IMAGE, COMPRESSED):
                    raise InputError(f"camera {k}: no image topic {t!r} in the bag (image topics: "
                                     f"{sorted(x for x, c in have.items() if c.msgtype in (IMAGE, COMPRESSED))})",
                                     file=path, field="image_topics")
            self.topics = {k: topics[k] for k in cam_ids}
            self.imu_topic = imu_topic
            self._topic_cam = {v: k for k, v in self.topics.items()}
            imu, times, self._bag_t, sizes = self._index(reader, path, have)
        finally:
            reader.close()
        if imu_duplicates not in ("error", "drop"):
            raise InputError(f"imu_duplicates must be 'error' or 'drop', not {imu_duplicates!r}",
                             field="imu_duplicates")
        if imu_duplicates == "drop":
            imu, _ = drop_duplicate_times(imu, f"{path} [{imu_topic}]")
        gaps = check_imu(imu, f"{path} [{imu_topic}]", None, max_imu_gap_s)
        frame_t, idx, unmatched = match_stereo(times, stereo_tolerance_ns)
        report_unmatched(unmatched, {k: len(t) for k, t in times.items()}, len(frame_t))
        self._idx = idx
        self._times = times
        if calib_obj is None and require_calib:
            raise InputError("no calibration for this bag: pass calib= (a Kalibr camchain.yaml or an ASL folder) "
                             "or put a *camchain*.yaml beside it", file=path)
        if calib_obj is not None:
            missing = [k for k in cam_ids if k not in calib_obj.cameras]
            if missing:
                raise InputError(f"no calibration for camera(s) {missing} (calibration has {calib_obj.cam_ids})",
                                 file=calib_file or path)
            calib_obj = calib_obj.restrict(cam_ids)
            if check_image_size:
                for k, size in sizes.items():
                    cam = calib_obj.cameras[k]
                    if size is not None and size != (cam.width, cam.height):
                        raise InputError(f"images on {self.topics[k]} are {size[0]}x{size[1]} but the calibration "
                                         f"of cam{k} says {cam.width}x{cam.height}", file=path,
                                         field=self.topics[k])
        gt = groundtruth if isinstance(groundtruth, Trajectory) else (
            read_trajectory(groundtruth) if isinstance(groundtruth, (str, Path)) else None)
        super().__init__(path, calib_obj, cam_ids, imu, frame_t, gt, unmatched, gaps)  # type: ignore[arg-type]
        for f in getattr(self, "_pre_skipped", []):  # image messages that could not be read while indexing
            self.skipped.add(*f)
        self._pre_skipped = []

    # ------------------------------------------------------------------------------------------
    def _deser(self, reader: Any, raw: bytes, conn: Any, where: str) -> Any:
        try:
            return reader.deserialize(raw, conn.msgtype)
        except Exception as e:  # corrupt payloads raise struct/index/serde errors alike
            raise CorruptImageError(f"cannot deserialize {conn.msgtype}: {type(e).__name__}: {e}", file=where) \
                from None

    def _index(self, reader: Any, path: Path, have: dict[str, Any]):
        imu_conn = have[self.imu_topic]
        cam_conns = [have[t] for t in self.topics.values()]
        t_imu, vals = [], []
        times: dict[int, list[int]] = {k: [] for k in self.topics}
        bag_t: dict[int, list[int]] = {k: [] for k in self.topics}
        sizes: dict[int, tuple[int, int] | None] = {k: None for k in self.topics}
        n_imu = 0
        ros1 = self.format == "ros1"
        for conn, t_bag, raw in _messages(reader, path, connections=[imu_conn, *cam_conns]):
            if conn.topic == self.imu_topic:
                n_imu += 1
                fast = imu_from_raw(raw, ros1)
                if fast is not None:
                    t_imu.append(fast[0])
                    vals.append(fast[1])
                    continue
                try:
                    m = reader.deserialize(raw, conn.msgtype)
                except Exception as e:  # see _deser
                    raise InputError(f"IMU message {n_imu} cannot be deserialized: {type(e).__name__}: {e}",
                                     file=path, field=self.imu_topic) from None
                t_imu.append(_stamp(m))
                w, a = m.angular_velocity, m.linear_acceleration
                vals.append((w.x, w.y, w.z, a.x, a.y, a.z))
                continue
            k = self._topic_cam[conn.topic]
            where = f"{path} [{conn.topic} #{len(times[k]) + 1}]"
            try:
                m = self._deser(reader, raw, conn, where)
            except CorruptImageError as e:
                log.warning("%s", e)
                self._pre_skipped = getattr(self, "_pre_skipped", []) + [(t_bag, k, where, e.reason)]
                continue
            times[k].append(_stamp(m))
            bag_t[k].append(int(t_bag))
            if sizes[k] is None:
                if hasattr(m, "width"):
                    sizes[k] = (int(m.width), int(m.height))
                else:
                    try:
                        img = image_from_msg(m, where)
                        sizes[k] = (img.shape[1], img.shape[0])
                    except CorruptImageError:
                        pass
        if not t_imu:
            raise InputError("no IMU messages", file=path, field=self.imu_topic)
        v = np.array(vals, dtype=float)
        imu = ImuData(np.array(t_imu, dtype=np.int64), v[:, :3], v[:, 3:])
        out_t, out_b = {}, {}
        for k in self.topics:
            t = np.array(times[k], dtype=np.int64)
            b = np.array(bag_t[k], dtype=np.int64)
            order = np.argsort(t, kind="stable")
            t, b = t[order], b[order]
            d = np.flatnonzero(np.diff(t) == 0)
            if d.size:
                raise InputError(f"duplicate image timestamp {t[d[0]]} ns (expected one image per stamp)",
                                 file=path, field=self.topics[k])
            out_t[k], out_b[k] = t, b
        return imu, out_t, out_b, sizes

    def _iter_frames(self, start: int, stop: int, decode: bool) -> Iterator[CameraFrame]:
        if start >= stop:
            return
        want: dict[tuple[int, int], int] = {}
        lo, hi = None, None
        for k in self.cam_ids:
            j = self._idx[k][start:stop]
            for i, t in zip(range(start, stop), self._times[k][j]):
                want[(k, int(t))] = i
            b = self._bag_t[k][j]
            lo = int(b.min()) if lo is None else min(lo, int(b.min()))
            hi = int(b.max()) if hi is None else max(hi, int(b.max()))
        # a frame's messages are all recorded by its deadline (latest recording time of its images)
        deadline = np.max([self._bag_t[k][self._idx[k]] for k in self.cam_ids], axis=0)
        ncam = len(self.cam_ids)
        pending: dict[int, dict[int, tuple[Any, str]]] = {}
        state = {"nxt": start}

        def ready(t_bag: float) -> Iterator[CameraFrame]:
            """Frames complete (yield) or past their deadline and incomplete (skip + count), in order."""
            while state["nxt"] < stop:
                i = state["nxt"]
                got = pending.get(i, {})
                if len(got) < ncam and t_bag <= deadline[i]:
                    return
                pending.pop(i, None)
                state["nxt"] = i + 1
                if len(got) < ncam:
                    for k in self.cam_ids:
                        if k not in got:
                            self.skipped.add(int(self.frame_times_ns[i]), k, f"{self.path} [{self.topics[k]}]",
                                             "image message not found or unreadable")
                    continue
                f = self._make(i, got)
                if not decode or self._decode(f):
                    yield f

        reader = _open_reader(self.path)
        try:
            conns = [c for c in reader.connections if c.topic in self._topic_cam and
                     self._topic_cam[c.topic] in self.cam_ids]
            for conn, t_bag, raw in _messages(reader, self.path, connections=conns, start=lo, stop=hi + 1):
                k = self._topic_cam[conn.topic]
                try:
                    m = reader.deserialize(raw, conn.msgtype)
                except Exception:  # corrupt payload: counted in the index pass; the frame times out below
                    m = None
                i = None if m is None else want.get((k, _stamp(m)))
                if i is not None and i >= state["nxt"]:
                    pending.setdefault(i, {})[k] = (m, f"{self.path} [{conn.topic} t={_stamp(m)}]")
                yield from ready(t_bag)
        finally:
            reader.close()
        yield from ready(float("inf"))

    def _make(self, i: int, msgs: dict[int, tuple[Any, str]]) -> CameraFrame | None:
        f = CameraFrame(t_ns=int(self.frame_times_ns[i]), index=i)
        for k, (m, where) in msgs.items():
            f.loaders[k] = self._loader(k, m, where, f.t_ns)
            f.paths[k] = where
        return f

    def _loader(self, k: int, msg: Any, where: str, t_ns: int) -> Callable[[], NDArray[np.uint8]]:
        cam = self.calib.cameras[k] if self.calib is not None else None
        skipped = self.skipped

        def load() -> NDArray[np.uint8]:
            try:
                img = image_from_msg(msg, where)
            except CorruptImageError as e:
                skipped.add(t_ns, k, where, e.reason)
                raise
            if cam is not None and (img.shape[1], img.shape[0]) != (cam.width, cam.height):
                reason = (f"image is {img.shape[1]}x{img.shape[0]} but the calibration of cam{k} says "
                          f"{cam.width}x{cam.height}")
                skipped.add(t_ns, k, where, reason)
                raise CorruptImageError(reason, file=where)
            return img

        return load

    def info(self) -> dict[str, Any]:
        calib = self.calib
        if calib is None:  # info without calibration: fill what the bag tells
            from vio.camera import Pinhole

            self.calib = Calibration({k: Pinhole(np.array([1.0, 1.0, 0.0, 0.0]), 0, 0) for k in self.cam_ids},
                                     {k: np.eye(4) for k in self.cam_ids})
        try:
            out = super().info()
        finally:
            self.calib = calib
        if calib is None:
            out["calibration"] = "none (pass calib=)"
            for k in self.cam_ids:
                out["cameras"][f"cam{k}"].update(model="unknown", resolution=None, summary="no calibration")
        for k in self.cam_ids:
            out["cameras"][f"cam{k}"]["topic"] = self.topics[k]
            out["cameras"][f"cam{k}"]["listed"] = int(len(self._times[k]))
        out["imu"]["topic"] = self.imu_topic
        return out


def _find_calib(path: Path, calib: Calibration | str | Path | None, imu_calib: str | Path | None
                ) -> tuple[Calibration | None, Path | None]:
    from vio.io.calib import read_calibration

    if isinstance(calib, Calibration):
        return calib, None
    if calib is not None:
        return read_calibration(calib, imu_calib), Path(calib)
    if not path.exists():
        raise InputError("bag not found", file=path)
    folder = path if path.is_dir() else path.parent
    cands = sorted(folder.glob("*camchain*.yaml"))
    if len(cands) == 1:
        return read_calibration(cands[0], imu_calib), cands[0]
    return None, None


# ----------------------------------------------------------------------------------------------
# writing
# ----------------------------------------------------------------------------------------------
def write_bag(seq: Sequence, path: str | Path, *, storage: str = "auto", compressed: bool = False,
              topics: dict[int, str] | None = None, imu_topic: str = "/imu0") -> Path:
    """Write a sequence's IMU samples and images into a ROS 1 ``.bag`` or a ROS 2 bag folder.

    ``storage``: ``"ros1"``, ``"sqlite3"``, ``"mcap"`` or ``"auto"`` (``.bag`` -> ros1, else sqlite3).
    Images go as ``sensor_msgs/Image`` mono8 (or ``CompressedImage`` PNG with ``compressed``) on
    ``/cam{k}/image_raw``; the recording time of each message is its header stamp.
    """
    import cv2
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    if storage == "auto":
        storage = "ros1" if path.suffix.lower() == ".bag" else "sqlite3"
    if storage not in ("ros1", "sqlite3", "mcap"):
        raise InputError(f"storage must be ros1, sqlite3 or mcap, not {storage!r}", field="storage")
    ros1 = storage == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    T = ts.types
    topics = topics or {k: f"/cam{k}/image_raw" + ("/compressed" if compressed else "") for k in seq.cam_ids}

    def header(t_ns: int, frame_id: str) -> Any:
        stamp = T["builtin_interfaces/msg/Time"](sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)
        if ros1:
            return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame_id)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def ser(msg: Any, typ: str) -> memoryview:
        return ts.serialize_ros1(msg, typ) if ros1 else ts.serialize_cdr(msg, typ)

    if ros1:
        from rosbags.rosbag1 import Writer as W1

        writer: Any = W1(path)
    else:
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as W2

        writer = W2(path, version=9, storage_plugin=StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3)
    Vec, Quat = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    zeros9 = np.zeros(9)
    with writer:
        imu_conn = writer.add_connection(imu_topic, IMU, typestore=ts)
        cam_conn = {k: writer.add_connection(topics[k], COMPRESSED if compressed else IMAGE, typestore=ts)
                    for k in seq.cam_ids}
        for ev in seq.events():
            if isinstance(ev, CameraFrame):
                for k in seq.cam_ids:
                    img = ev.image(k)
                    if compressed:
                        ok, buf = cv2.imencode(".png", img)
                        msg = T[COMPRESSED](header=header(ev.t_ns, f"cam{k}"), format="mono8; png compressed",
                                            data=buf.reshape(-1))
                        writer.write(cam_conn[k], ev.t_ns, ser(msg, COMPRESSED))
                    else:
                        msg = T[IMAGE](header=header(ev.t_ns, f"cam{k}"), height=img.shape[0], width=img.shape[1],
                                       encoding="mono8", is_bigendian=0, step=img.shape[1],
                                       data=np.ascontiguousarray(img).reshape(-1))
                        writer.write(cam_conn[k], ev.t_ns, ser(msg, IMAGE))
            else:
                g, a = ev.gyro, ev.accel
                msg = T[IMU](header=header(ev.t_ns, "imu0"), orientation=Quat(x=0.0, y=0.0, z=0.0, w=1.0),
                             orientation_covariance=np.array([-1.0, *zeros9[1:]]),
                             angular_velocity=Vec(x=float(g[0]), y=float(g[1]), z=float(g[2])),
                             angular_velocity_covariance=zeros9.copy(),
                             linear_acceleration=Vec(x=float(a[0]), y=float(a[1]), z=float(a[2])),
                             linear_acceleration_covariance=zeros9.copy())
                writer.write(imu_conn, ev.t_ns, ser(msg, IMU))
    return path
