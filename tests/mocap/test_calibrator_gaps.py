"""The calibrator's still window across sensor dropouts: a sample with one sensor missing
for a moment (a CAN frame lost on a busy bus) is passed over and the window goes on; a
sensor missing for longer than ``max_gap_s`` restarts it, as does a pause in the samples."""

from __future__ import annotations

import numpy as np

from mocapd.mocap.calibration import Calibrator

SEGMENTS = ["pelvis", "thorax", "head"]
RATE = 100.0


def _still(n: int = 3) -> tuple[np.ndarray, np.ndarray]:
    position = np.array([[0.0, 1.0, 0.0], [0.0, 1.4, 0.0], [0.0, 1.7, 0.0]])[:n]
    orientation = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    return position, orientation


def _feed(cal: Calibrator, times, missing=lambda i: None):
    """Feed still samples at ``times``; ``missing(i)`` names a sensor index absent."""
    position, orientation = _still()
    done_at = None
    for i, t in enumerate(times):
        valid = np.ones(3, dtype=bool)
        gone = missing(i)
        if gone is not None:
            valid[gone] = False
        status = cal.add(t, position, orientation, valid)
        if status.state == "done" and done_at is None:
            done_at = t
    return done_at


def test_isolated_dropouts_do_not_restart_the_window():
    cal = Calibrator(SEGMENTS, window_s=1.0)
    times = np.arange(0, 1.5, 1 / RATE)
    done_at = _feed(cal, times, missing=lambda i: 2 if i % 7 == 3 else None)
    assert cal.result is not None
    assert done_at is not None and done_at <= 1.0 + 2 / RATE


def test_a_dropout_reports_the_missing_sensor_while_collecting():
    cal = Calibrator(SEGMENTS, window_s=1.0)
    position, orientation = _still()
    cal.add(0.0, position, orientation, np.ones(3, bool))
    status = cal.add(0.01, position, orientation, np.array([True, True, False]))
    assert status.state == "collecting" and "head" in status.reason


def test_a_sensor_missing_longer_than_the_gap_restarts_the_window():
    cal = Calibrator(SEGMENTS, window_s=1.0, max_gap_s=0.1)
    times = np.arange(0, 2.5, 1 / RATE)
    # head missing from 0.5 s to 0.8 s: the window starts again after it
    done_at = _feed(cal, times, missing=lambda i: 2 if 0.5 <= times[i] < 0.8 else None)
    assert done_at is not None and done_at >= 1.8 - 1e-9


def test_a_pause_in_the_samples_restarts_the_window():
    cal = Calibrator(SEGMENTS, window_s=1.0, max_gap_s=0.1)
    times = np.concatenate([np.arange(0, 0.6, 1 / RATE), np.arange(1.0, 2.5, 1 / RATE)])
    done_at = _feed(cal, times)
    assert done_at is not None and done_at >= 2.0 - 1e-9
