"""The fast 16-bit PNG reader against OpenCV's, on OpenCV's files and on hand-made ones."""

import struct
import zlib

import cv2
import numpy as np
import pytest

from ugrt.datasets.io import FormatError
from ugrt.datasets.png16 import decode_gray16
from ugrt.datasets.session import read_depth_png


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(body, zlib.crc32(kind)))


def _png(img: np.ndarray, filters: list[int]) -> bytes:
    """A 16-bit grey PNG with the given filter type per row (0 None, 1 Sub, 2 Up)."""
    h, w = img.shape
    b = img.astype(">u2").view(np.uint8).reshape(h, 2 * w).astype(np.int32)
    rows = []
    for r, f in enumerate(filters):
        if f == 0:
            out = b[r]
        elif f == 1:
            out = b[r] - np.concatenate([[0, 0], b[r, :-2]])
        else:
            out = b[r] - (b[r - 1] if r else 0)
        rows.append(bytes([f]) + (out % 256).astype(np.uint8).tobytes())
    ihdr = struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(b"".join(rows))) \
        + _chunk(b"IEND", b"")


@pytest.mark.parametrize("level", [0, 1, 3, 9])
def test_opencv_files_decode_exactly(level):
    rng = np.random.default_rng(level)
    img = rng.integers(0, 65536, (37, 53), dtype=np.uint16)
    img[5:9] = 0                       # holes, as depth has
    img[:, 20] = 65535
    # OpenCV's default filter is "Sub"; naming a compression level alone switches to adaptive filters
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB,
                                         cv2.IMWRITE_PNG_COMPRESSION, level])
    assert ok
    out = decode_gray16(buf.tobytes())
    assert out is not None and out.dtype == np.uint16
    np.testing.assert_array_equal(out, img)
    np.testing.assert_array_equal(decode_gray16(cv2.imencode(".png", img)[1].tobytes()), img)
    for step in (2, 3):
        np.testing.assert_array_equal(decode_gray16(buf.tobytes(), step), img[::step, ::step])


def test_mixed_none_and_sub_rows():
    img = np.random.default_rng(1).integers(0, 65536, (6, 9), dtype=np.uint16)
    data = _png(img, [0, 1, 1, 0, 1, 0])
    np.testing.assert_array_equal(decode_gray16(data), img)
    np.testing.assert_array_equal(decode_gray16(data, 2), img[::2, ::2])


def test_other_filters_and_formats_go_to_opencv(tmp_path):
    img = np.random.default_rng(2).integers(1, 65536, (6, 9), dtype=np.uint16)
    up = _png(img, [1, 2, 1, 1, 2, 0])
    assert decode_gray16(up) is None    # an "Up" row: not this fast path
    adaptive = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 9])[1].tobytes()
    for name, data in (("up.png", up), ("adaptive.png", adaptive)):
        p = tmp_path / name
        p.write_bytes(data)
        np.testing.assert_allclose(read_depth_png(p, 0.001), img.astype(np.float32) * np.float32(0.001))
        np.testing.assert_allclose(read_depth_png(p, 0.001, 2), img[::2, ::2].astype(np.float32) * np.float32(0.001))
    ok, buf = cv2.imencode(".png", (img // 256).astype(np.uint8))
    assert decode_gray16(buf.tobytes()) is None   # 8 bits
    p8 = tmp_path / "eight.png"
    p8.write_bytes(buf.tobytes())
    with pytest.raises(FormatError, match="16-bit"):
        read_depth_png(p8, 0.001)


def test_damaged_files_are_refused(tmp_path):
    img = np.random.default_rng(3).integers(0, 65536, (20, 30), dtype=np.uint16)
    data = bytearray(cv2.imencode(".png", img)[1].tobytes())
    bad = bytearray(data)
    bad[60] ^= 0xFF                     # inside IDAT: its CRC no longer holds
    assert decode_gray16(bytes(bad)) is None
    assert decode_gray16(bytes(data[:len(data) // 2])) is None
    ihdr = struct.pack(">IIBBBBB", 30, 20, 16, 0, 0, 0, 0)
    garbled = b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", b"not a zlib stream") + _chunk(b"IEND", b"")
    assert decode_gray16(garbled) is None        # CRCs right, stream wrong
    p = tmp_path / "cut.png"
    p.write_bytes(bytes(data[:len(data) // 2]))
    with pytest.raises(FormatError, match="cut.png"):
        read_depth_png(p, 0.001)
