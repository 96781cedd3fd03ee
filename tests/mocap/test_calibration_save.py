"""Calibration.save writes whole or not at all: a failed write keeps the old file and
leaves no ``.tmp`` beside it."""

from __future__ import annotations

import errno
from pathlib import Path

import numpy as np
import pytest

from mocapd.mocap.calibration import Calibration


def _calibration(heading: float) -> Calibration:
    return Calibration(segments=["pelvis", "head"], offsets=np.tile([1.0, 0, 0, 0], (2, 1)),
                       heading=heading)


def test_save_then_load_round_trips(tmp_path):
    path = tmp_path / "cal.json"
    _calibration(0.5).save(path)
    assert Calibration.load(path).heading == pytest.approx(0.5)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.json"]


def test_a_save_that_cannot_replace_its_target_leaves_no_tmp(tmp_path):
    target = tmp_path / "cal.json"
    target.mkdir()  # a folder where the file should go: the move over it fails
    with pytest.raises(OSError):
        _calibration(0.5).save(target)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.json"]
    assert target.is_dir()


def test_a_write_failing_midway_keeps_the_old_file_and_leaves_no_tmp(tmp_path, monkeypatch):
    path = tmp_path / "cal.json"
    _calibration(0.5).save(path)
    old = path.read_text()

    def disk_full(self: Path, text: str, encoding: str | None = None) -> int:
        with open(self, "w", encoding=encoding) as out:
            out.write(text[:10])
        raise OSError(errno.ENOSPC, "No space left on device", str(self))

    monkeypatch.setattr(Path, "write_text", disk_full)
    with pytest.raises(OSError, match="No space"):
        _calibration(1.5).save(path)
    monkeypatch.undo()
    assert path.read_text() == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.json"]
