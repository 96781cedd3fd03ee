"""What every figure test checks of a picture file: a real PNG of the expected size whose
pixels are not all one colour."""

from __future__ import annotations

import struct
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) from the PNG's header chunk."""
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    assert head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


@pytest.fixture
def check_picture() -> Callable[[Path, tuple[int, int]], np.ndarray]:
    """``check(path, (width, height))``: the file is a PNG of that size and not blank;
    returns its pixels (H, W, channels)."""
    image = pytest.importorskip("matplotlib.image", reason="the figures need matplotlib "
                                "(pip install 'mocapd[plot]')")

    def check(path: Path, size: tuple[int, int]) -> np.ndarray:
        assert path.is_file(), f"{path} was not written"
        assert png_size(path) == size
        pixels = image.imread(path)
        assert pixels.shape[:2] == (size[1], size[0])
        colours = np.unique(pixels.reshape(-1, pixels.shape[-1]), axis=0)
        assert len(colours) > 20, f"{path}: {len(colours)} colours, blank"
        # drawn over a good part of the picture, not a few stray pixels on white
        ink = np.any(pixels[..., :3] < 0.9, axis=-1).mean()
        assert ink > 0.01, f"{path}: only {100 * ink:.2f}% of the pixels drawn"
        return pixels

    return check
