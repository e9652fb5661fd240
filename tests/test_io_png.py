"""vio.io.png.decode_gray8: the fast 8-bit grey PNG path agrees with OpenCV (and the pixels) or declines."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vio.io import png
from vio.io.images import CorruptImageError, decode_image


def _chunk(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


def _paeth(a: int, b: int, c: int) -> int:
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    return a if pa <= pb and pa <= pc else (b if pb <= pc else c)


def encode_png(img: np.ndarray, filters: list[int], *, chunk: int = 0, level: int = 6) -> bytes:
    """An 8-bit grey PNG of ``img`` with row ``r`` filtered by ``filters[r]`` (0 None, 1 Sub, 2 Up,
    3 Average, 4 Paeth), its zlib stream split into IDAT chunks of ``chunk`` bytes (0: one)."""
    h, w = img.shape
    x = img.astype(np.int64)
    rows = []
    for r in range(h):
        cur = x[r]
        up = x[r - 1] if r else np.zeros(w, np.int64)
        left = np.concatenate([[0], cur[:-1]])
        ul = np.concatenate([[0], up[:-1]])
        f = filters[r]
        if f == 0:
            out = cur
        elif f == 1:
            out = cur - left
        elif f == 2:
            out = cur - up
        elif f == 3:
            out = cur - (left + up) // 2
        else:
            out = cur - np.array([_paeth(int(a), int(b), int(c)) for a, b, c in zip(left, up, ul)])
        rows.append(bytes([f]) + (out % 256).astype(np.uint8).tobytes())
    data = zlib.compress(b"".join(rows), level)
    parts = [data] if chunk <= 0 else [data[i:i + chunk] for i in range(0, len(data), chunk)]
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"tEXt", b"Software\x00test")
            + b"".join(_chunk(b"IDAT", p) for p in parts) + _chunk(b"IEND", b""))


def _cv(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


@pytest.fixture
def image(rng) -> np.ndarray:
    return rng.integers(0, 256, (37, 53), dtype=np.uint8)


@pytest.mark.parametrize("params", [[], [cv2.IMWRITE_PNG_COMPRESSION, 0], [cv2.IMWRITE_PNG_COMPRESSION, 9],
                                    [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]])
def test_opencv_files_decode_like_opencv(image, params) -> None:
    data = cv2.imencode(".png", image, params)[1].tobytes()
    out = png.decode_gray8(data)
    if out is not None:  # OpenCV's default (Sub on every row) must take the fast path
        assert np.array_equal(out, image)
    else:
        assert params, "OpenCV's default PNG must take the fast path"
    assert np.array_equal(decode_image(data, "x.png"), image)


@pytest.mark.parametrize("filters", ["0", "1", "2", "012", "210", "2111", "0120"])
def test_none_sub_up_and_their_mixtures(image, filters) -> None:
    f = [int(filters[r * len(filters) // image.shape[0]]) for r in range(image.shape[0])]
    data = encode_png(image, f, chunk=97)
    assert np.array_equal(_cv(data), image)  # the test encoder is right
    out = png.decode_gray8(data)
    assert out is not None and out.dtype == np.uint8 and np.array_equal(out, image)
    assert np.array_equal(png.decode_gray8(np.frombuffer(data, np.uint8)), image)  # from a numpy buffer
    assert np.array_equal(png.decode_gray8(memoryview(data)), image)


@pytest.mark.parametrize("f", [3, 4])
def test_average_and_paeth_are_left_to_opencv(image, f) -> None:
    filters = [1] * image.shape[0]
    filters[5] = f
    data = encode_png(image, filters)
    assert png.decode_gray8(data) is None
    assert np.array_equal(decode_image(data, "x.png"), image)


def test_row_by_row_adaptive_filtering_is_left_to_opencv(image) -> None:
    data = encode_png(image, [r % 3 for r in range(image.shape[0])])  # a new run every row
    assert png.decode_gray8(data) is None
    assert np.array_equal(decode_image(data, "x.png"), image)


@pytest.mark.parametrize("img", [np.zeros((8, 9, 3), np.uint8), np.zeros((8, 9), np.uint16),
                                 np.zeros((8, 9, 4), np.uint8)])
def test_other_formats_decline(img) -> None:
    assert png.decode_gray8(cv2.imencode(".png", img)[1].tobytes()) is None


def test_not_a_png_declines() -> None:
    jpeg = cv2.imencode(".jpg", np.zeros((8, 8), np.uint8))[1].tobytes()
    for data in (b"", b"\x89PNG\r\n\x1a\n", jpeg, b"x" * 100):
        assert png.decode_gray8(data) is None


def test_damaged_streams_decline_and_decode_image_reports_them(image) -> None:
    data = bytearray(encode_png(image, [1] * image.shape[0], level=0))  # stored: a flipped byte is a pixel
    i = data.index(b"IDAT") + 4 + 100
    data[i] ^= 0x5A
    assert png.decode_gray8(bytes(data)) is None  # Adler-32 of the zlib stream
    with pytest.raises(CorruptImageError):
        decode_image(bytes(data), "x.png")  # libpng: the chunk CRC
    good = encode_png(image, [1] * image.shape[0])
    cut = good[:good.index(b"IDAT") + 30] + good[good.index(b"IEND") - 4:]  # IDAT shortened, header kept
    assert png.decode_gray8(cut) is None
    wrong_size = good.replace(struct.pack(">II", 53, 37), struct.pack(">II", 52, 37), 1)
    assert png.decode_gray8(wrong_size) is None  # decoded length does not match the header


def test_plain_zlib_fallback(image, monkeypatch) -> None:
    monkeypatch.setattr(png, "_inflate", zlib)
    data = encode_png(image, [2] * 10 + [1] * 27)
    assert np.array_equal(png.decode_gray8(data), image)


def test_scratch_buffers_follow_the_image_size(rng) -> None:
    for shape in ((5, 7), (40, 3), (5, 7), (1, 1)):
        img = rng.integers(0, 256, shape, dtype=np.uint8)
        assert np.array_equal(png.decode_gray8(encode_png(img, [1] * shape[0])), img)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 40), st.integers(1, 40), st.integers(0, 2**32 - 1), st.integers(0, 9),
       st.integers(0, 50), st.lists(st.integers(0, 2), min_size=1, max_size=4))
def test_property_random_images(h, w, seed, level, chunk, pattern) -> None:
    img = np.random.default_rng(seed).integers(0, 256, (h, w), dtype=np.uint8)
    filters = [pattern[r * len(pattern) // h] for r in range(h)]
    data = encode_png(img, filters, chunk=chunk, level=level)
    out = png.decode_gray8(data)
    assert out is not None and np.array_equal(out, img)
    assert np.array_equal(_cv(data), img)
