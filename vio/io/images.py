"""Image files: a cheap integrity check (signature, end marker, size from the header) and decoding to grayscale.

Shared by the folder reader (:mod:`vio.io.asl`) and the bag reader (:mod:`vio.io.bag`); what a reader does with
a corrupt image is the policy of :mod:`vio.io.sequence_base`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from vio.errors import InputError


class CorruptImageError(InputError):
    """An image that cannot be used: it cannot be decoded (truncated, wrong format, corrupt) or its size is
    not the calibration's. The readers skip its frame (see :mod:`vio.io.sequence_base`)."""


_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"


def _jpeg_size(head: bytes) -> tuple[int, int] | None:
    i = 2
    n = len(head)
    while i + 4 <= n:
        if head[i] != 0xFF:
            return None
        marker = head[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        seg = int.from_bytes(head[i + 2:i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 9 > n:
                return None
            h = int.from_bytes(head[i + 5:i + 7], "big")
            w = int.from_bytes(head[i + 7:i + 9], "big")
            return w, h
        i += 2 + seg
    return None


def image_check(data: bytes | memoryview | NDArray[np.uint8]) -> tuple[str, tuple[int, int] | None, str | None]:
    """Inspect encoded image bytes without decoding: ``(kind, (w, h) or None, problem or None)``.

    PNG and JPEG are checked for their signature and their end marker (a truncated file fails); other
    formats pass (``kind='other'``) and are only checked when decoded."""
    n = len(data)
    if n == 0:
        return "empty", None, "empty file"
    head = bytes(data[:24])
    tail = bytes(data[-32:])
    if head.startswith(_PNG_SIG):
        size = None
        if len(head) >= 24 and head[12:16] == b"IHDR":
            size = (int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big"))
        if not tail.endswith(_PNG_END):
            return "png", size, "truncated PNG (no IEND chunk at the end)"
        return "png", size, None
    if head.startswith(b"\xff\xd8"):
        size = _jpeg_size(bytes(data[:65536]))
        if b"\xff\xd9" not in tail:
            return "jpeg", size, "truncated JPEG (no end-of-image marker)"
        return "jpeg", size, None
    return "other", None, None


def decode_image(data: NDArray[np.uint8] | bytes, source: str) -> NDArray[np.uint8]:
    """Decode encoded image bytes to uint8 grayscale; :class:`CorruptImageError` when it cannot be.

    8-bit grey PNGs with the None / Sub / Up row filters go through :func:`vio.io.png.decode_gray8`
    (2-3x faster than OpenCV on them), everything else through ``cv2.imdecode``."""
    import cv2

    from vio.io.png import decode_gray8

    kind, _, problem = image_check(data)
    if problem:
        raise CorruptImageError(problem, file=source)
    img = decode_gray8(data) if kind == "png" else None
    if img is not None:
        return img
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)  # fastest for the usual 8-bit grayscale files
    if img is None:
        raise CorruptImageError("cannot decode image (corrupt or unsupported format)", file=source)
    if img.ndim == 3 or img.dtype != np.uint8:
        img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    return img


def read_image_file(path: str) -> NDArray[np.uint8]:
    """Read and decode one image file (grayscale uint8)."""
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise InputError("image file not found", file=path) from None
    except OSError as e:
        raise InputError(f"cannot read image: {e.strerror}", file=path) from None
    return decode_image(data, path)


def file_image_check(path: str) -> tuple[str, tuple[int, int] | None, str | None]:
    """:func:`image_check` reading only the head and the tail of a file."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(65536)
            if len(head) == 65536:
                fh.seek(-32, 2)
                head += fh.read(32)  # the end marker is all image_check reads past the header
    except FileNotFoundError:
        return "missing", None, "image file not found"
    except OSError as e:
        return "error", None, f"cannot read image: {e.strerror}"
    return image_check(head)
