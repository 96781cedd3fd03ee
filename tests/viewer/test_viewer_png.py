"""The screenshot reader of the viewer tests (``viewer_harness.read_png``) gives back the
pixels of PNGs whose rows use each of PNG's five filters, in every colour type it reads."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from viewer_harness import read_png

COLOUR = {1: 0, 2: 4, 3: 2, 4: 6}  # channels: PNG colour type


def _predict(kind: int, a: int, b: int, c: int) -> int:
    if kind == 0:
        return 0
    if kind == 1:
        return a
    if kind == 2:
        return b
    if kind == 3:
        return (a + b) // 2
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    return a if pa <= pb and pa <= pc else (b if pb <= pc else c)


def _png(pixels: np.ndarray, kinds: np.ndarray) -> bytes:
    """``pixels`` (H, W, channels) uint8 as a PNG, row ``y`` filtered with ``kinds[y]``."""
    height, width, channels = pixels.shape
    flat = pixels.reshape(height, width * channels).astype(int)
    rows = []
    prev = [0] * (width * channels)
    for y in range(height):
        line = flat[y].tolist()
        filtered = []
        for x, value in enumerate(line):
            a = line[x - channels] if x >= channels else 0
            c = prev[x - channels] if x >= channels else 0
            filtered.append((value - _predict(int(kinds[y]), a, prev[x], c)) % 256)
        rows.append(bytes([int(kinds[y])]) + bytes(filtered))
        prev = line

    def chunk(kind: bytes, body: bytes) -> bytes:
        return (struct.pack(">I", len(body)) + kind + body
                + struct.pack(">I", zlib.crc32(kind + body)))

    header = struct.pack(">IIBBBBB", width, height, 8, COLOUR[channels], 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
            + chunk(b"IDAT", zlib.compress(b"".join(rows))) + chunk(b"IEND", b""))


@pytest.mark.parametrize("channels", sorted(COLOUR))
def test_every_filter_reads_back_the_pixels(channels):
    rng = np.random.default_rng(channels)
    for trial in range(6):
        height, width = (int(v) for v in rng.integers(1, 24, 2))
        pixels = rng.integers(0, 256, (height, width, channels)).astype(np.uint8)
        if trial % 2:  # smooth rows, as a screenshot's, where the predictions are close
            pixels = np.cumsum(pixels // 16, axis=1).astype(np.uint8)
        kinds = rng.integers(0, 5, height)
        kinds[: min(5, height)] = np.arange(min(5, height))
        got = read_png(_png(pixels, kinds))
        assert got.dtype == np.uint8
        np.testing.assert_array_equal(got, pixels)


def test_not_a_png_is_refused():
    with pytest.raises(ValueError):
        read_png(b"GIF89a")
