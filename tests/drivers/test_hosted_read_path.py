"""The hosted read's per-frame glue: its test for a valid reading (the watchdog) against
``ndarray.any``, and its delivery against ``Device._deliver``."""

from __future__ import annotations

import os
import tty
from typing import Any

import numpy as np
import pytest

from mocapd.drivers.device import Device, HostedStream, _StoppableLink
from mocapd.drivers.flock.driver import FlockDriver
from mocapd.drivers.frame import SensorFrame
from mocapd.drivers.transports.serial_link import SerialLink


def _frame(valid: Any, n: int = 4) -> SensorFrame:
    return SensorFrame("f", 0, np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)), valid,
                       1, 0, None, True, {}, None)


@pytest.fixture
def hosted():
    master, slave = os.openpty()
    tty.setraw(slave)
    port = os.ttyname(slave)
    link = SerialLink(port)
    os.close(slave)
    got: list[SensorFrame] = []
    device = Device(FlockDriver("f", {"birds": 4}), {"port": port}, got.append)
    stream = HostedStream(device, _StoppableLink(link, device._stop, "serial"),
                          link.fileno())
    yield stream, got
    link.close()
    os.close(master)


def _valid_arrays(rng: np.random.Generator) -> list[Any]:
    out: list[Any] = [np.zeros(0, dtype=bool), np.zeros(12, dtype=bool),
                      np.ones(1, dtype=bool), [False, False], [0, 1], (0.0,)]
    for _ in range(300):
        n = int(rng.integers(1, 40))
        v = rng.random(n) < rng.choice([0.0, 0.02, 0.5])
        kind = rng.integers(4)
        if kind == 1:
            v = np.repeat(v, 3)[::3]  # not contiguous
        elif kind == 2:  # bytes other than 0 and 1 under a bool view
            v = (rng.integers(0, 3, n) * (rng.random(n) < 0.1)).astype(np.uint8).view(bool)
        elif kind == 3:
            v = v.astype(np.int8)  # another dtype: the general path
        out.append(v)
    return out


def test_a_valid_reading_is_found_as_ndarray_any_finds_it(hosted):
    stream, got = hosted
    # frames no plausibility stage counted (a driver without an enabled stage): the
    # watchdog tests their flags itself
    stream._stage = None
    rng = np.random.default_rng(11)
    for valid in _valid_arrays(rng):
        n = len(valid)
        stream.valid = False
        before = stream.watchdog_due_ns = 0
        frames = [_frame(np.zeros(n, dtype=bool), n), _frame(valid, n)]
        stream._read = lambda frames=frames: frames
        assert stream.on_readable() is True
        expected = bool(np.asarray(valid).any())
        assert stream.valid is expected
        assert (stream.watchdog_due_ns != before) is expected
    assert len(got) == 2 * len(_valid_arrays(np.random.default_rng(11)))


def test_the_hosted_delivery_is_device_deliver(hosted):
    stream, got = hosted
    twin_got: list[SensorFrame] = []
    twin = Device(FlockDriver("f", {"birds": 4}), {"port": "loop://"}, twin_got.append)

    def flaky(sink: list[SensorFrame]) -> Any:
        def on_frame(frame: SensorFrame) -> None:
            sink.append(frame)
            if frame.sequence % 4 == 2:
                raise ValueError("consumer")
        return on_frame

    stream.device._on_frame = flaky(got)
    twin._on_frame = flaky(twin_got)
    rng = np.random.default_rng(2)
    for k in range(60):
        count = int(rng.integers(1, 4))
        frames = [_frame(np.ones(4, dtype=bool)) for _ in range(count)]
        twins = [_frame(np.ones(4, dtype=bool)) for _ in range(count)]
        if k % 5 == 0:  # a decoder's own decoded stamp is kept
            frames[0].decoded_ns = twins[0].decoded_ns = 7
        stream._read = lambda frames=frames: frames
        assert stream.on_readable() is True
        now = stream.device._last_frame_ns  # the stamp the hosted read took
        twin._deliver(twins, now)
        for a, b in zip(frames, twins, strict=True):
            assert (a.sequence, a.decoded_ns) == (b.sequence, b.decoded_ns)
        assert len(stream.device._recent) == len(twin._recent)
    assert stream.device._frames == twin._frames == len(got) == len(twin_got)
    assert stream.device.driver.faults.snapshot() == twin.driver.faults.snapshot()
    assert twin.driver.faults.snapshot()["consumer_error"] > 10
