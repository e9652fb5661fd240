"""A fast decoder for the common case of 8-bit greyscale PNG files, with OpenCV for everything else.

A PNG image is a zlib stream of rows, each prefixed by a filter type. libpng (behind ``cv2.imdecode``)
inflates row by row and undoes the filters byte by byte; for an 8-bit grey image whose rows use only the
filters None, Sub (each byte adds the one to its left: a running sum along the row) and Up (adds the byte
above: a running sum down the column), both steps vectorise: one ``decompress`` call for the whole stream
(ISA-L's inflate from the ``isal`` package when it is installed, else ``zlib``) and, per run of rows
with the same filter, the running sums modulo 256 from OpenCV's integral image. This is what
OpenCV writes by default (Sub on every row), so rendered sequences decode about twice as fast; images
with the Average or Paeth filters (adaptive filtering, as in EuRoC's files), another bit depth, colour,
a palette or interlacing return ``None`` and are left to OpenCV.

Integrity: the zlib stream's Adler-32 checksum covers the decoded bytes, and the decoded size must match
the header; the chunk CRCs are not checked (a damaged byte in a chunk shows up in the zlib stream).
Anything unexpected makes :func:`decode_gray8` return ``None``, so OpenCV decides (and reports corruption).
"""

from __future__ import annotations

import struct
import sys
import threading
import zlib

import cv2
import numpy as np
from numpy.typing import NDArray

try:  # ISA-L inflate: about 2x zlib's speed on these images
    from isal import isal_zlib as _inflate
except ImportError:  # pragma: no cover - depends on the installation
    _inflate = zlib

#: Name of the inflate implementation in use ("isal" or "zlib").
INFLATE = "isal" if _inflate is not zlib else "zlib"

_SIG = b"\x89PNG\r\n\x1a\n"
#: More runs of equal filter type than this (adaptive filtering row by row): leave it to OpenCV.
_MAX_RUNS = 16
#: Larger images are left to OpenCV (the int32 integral image of the running sums must not overflow).
_MAX_PIXELS = (2**31 - 1) // 255
_LITTLE = sys.byteorder == "little"
_local = threading.local()


def _idat(buf: memoryview) -> tuple[tuple[int, ...], bytes | memoryview] | None:
    """``(IHDR fields, concatenated IDAT payload)`` of a PNG in ``buf``, or None when it is not one we take."""
    if len(buf) < 45 or bytes(buf[:8]) != _SIG or bytes(buf[12:16]) != b"IHDR":
        return None
    ihdr = struct.unpack_from(">IIBBBBB", buf, 16)
    parts: list[memoryview] = []
    i, n = 33, len(buf)
    while i + 8 <= n:
        (length,) = struct.unpack_from(">I", buf, i)
        kind = bytes(buf[i + 4:i + 8])
        end = i + 12 + length
        if end > n:
            return None
        if kind == b"IDAT":
            parts.append(buf[i + 8:i + 8 + length])
        elif kind == b"IEND":
            break
        i = end
    else:
        return None  # no IEND
    if not parts:
        return None
    return ihdr, parts[0] if len(parts) == 1 else b"".join(parts)


def decode_gray8(data: bytes | memoryview | NDArray[np.uint8]) -> NDArray[np.uint8] | None:
    """Decode an 8-bit greyscale, non-interlaced PNG whose rows use the None / Sub / Up filters only.

    Returns the image ``(h, w)`` uint8, or ``None`` for any other (or damaged) file: decode those with
    ``cv2.imdecode``."""
    buf = memoryview(data).cast("B") if not isinstance(data, np.ndarray) else memoryview(np.ascontiguousarray(data))
    parsed = _idat(buf)
    if parsed is None:
        return None
    (w, h, depth, colour, compression, filtering, interlace), payload = parsed
    if (depth, colour, compression, filtering, interlace) != (8, 0, 0, 0, 0) or not 0 < w * h <= _MAX_PIXELS:
        return None
    size = h * (w + 1)
    try:
        raw = _inflate.decompress(payload)
    except (_inflate.error, ValueError, OverflowError):  # a damaged stream
        return None
    if len(raw) != size:
        return None
    rows = np.frombuffer(raw, np.uint8).reshape(h, w + 1)
    kinds, px = rows[:, 0], rows[:, 1:]
    if int(kinds.max()) > 2:
        return None  # Average / Paeth (or invalid): sequential per byte, OpenCV's job
    starts = np.flatnonzero(kinds[1:] != kinds[:-1]) + 1
    if len(starts) >= _MAX_RUNS:
        return None
    out = np.empty((h, w), np.uint8)
    integral, diff = _scratch(h, w)
    bounds = [0, *starts.tolist(), h]
    for a, b in zip(bounds[:-1], bounds[1:]):
        kind = kinds[a]
        if kind == 0:
            out[a:b] = px[a:b]
            continue
        # running sums from the integral image (SIMD in OpenCV; numpy's uint8 cumsum is 3x slower): row
        # r, column c of a Sub run is I[r+1, c+1] - I[r, c+1], of an Up run I[r+1, c+1] - I[r+1, c]; the
        # low byte of the int32 difference is the sum modulo 256
        n = b - a
        s, d = integral[:n + 1], diff[:n]
        cv2.integral(px[a:b], sum=s)
        cv2.subtract(s[1:, 1:], s[:-1, 1:] if kind == 1 else s[1:, :-1], dst=d)
        np.copyto(out[a:b], d.view(np.uint8)[:, ::4] if _LITTLE else (d & 0xFF))
        if kind == 2 and a > 0:
            out[a:b] += out[a - 1]
    return out


def _scratch(h: int, w: int) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
    """Per-thread int32 buffers for the integral image and the differences, reused between images:
    fresh megabyte-sized arrays cost page faults that can take longer than the arithmetic."""
    bufs = getattr(_local, "bufs", None)
    if bufs is None or bufs[1].shape != (h, w):
        bufs = (np.empty((h + 1, w + 1), np.int32), np.empty((h, w), np.int32))
        _local.bufs = bufs
    return bufs
