"""The hosted read's per-frame glue without its extra calls, against what it replaces.

- the plausibility stage's count of frames that kept a valid reading (``valid_frames``,
  which the hosted read's watchdog compares) moves exactly when the frame's flags after
  the check hold a valid reading, JIT on and off, over damaged random streams;
- the stage's frame period without ``deque.count`` is the frozen stage's
  (``reference_plausibility_fast``) over receive stamps that repeat and go backwards;
- ``FrameHandover.put_hosted`` leaves the hand-over as ``put`` leaves it (frames,
  counters, drops), without a wake-up;
- the serial link's direct descriptor is withdrawn by ``cancel`` and ``close``, and the
  recordable proxy offers it with its recording as the tap (``tapped`` while it records).
"""

from __future__ import annotations

import contextlib
import os
import tty

import numpy as np
import pytest
import reference_plausibility_fast as ref
from support import wait_until
from test_plausibility_equivalence import SHAPES, stream
from test_plausibility_fast_equivalence import _flip_some

from mocapd import jit
from mocapd.daemon.config import DeviceConfig
from mocapd.daemon.frames import FrameHandover
from mocapd.daemon.service import DeviceRecording
from mocapd.drivers import plausibility as new
from mocapd.drivers.frame import SensorFrame
from mocapd.drivers.transports.serial_link import SerialLink
from mocapd.faults import FaultCounter


@pytest.mark.parametrize("switch", ["on", "off"])
@pytest.mark.parametrize("shape", sorted(SHAPES))
def test_the_valid_frame_count_follows_the_checked_flags(shape, switch, monkeypatch):
    if switch == "off":
        monkeypatch.setenv(jit.ENV, "0")
    else:
        monkeypatch.delenv(jit.ENV, raising=False)
    n, has_position, period_ns = SHAPES[shape]
    kinds = set()
    for seed in range(6):
        rng = np.random.default_rng(seed + 100 * n)
        stage = new.PlausibilityFilter(new.PlausibilityLimits(), FaultCounter("d"), "d")
        assert (stage._kernel is None) == (switch == "off" or not jit.enabled())
        for k, (p, q, valid, t_ns) in enumerate(
                stream(n, has_position, period_ns, 200, seed, (0.0, 1.0, 3.0)[seed % 3])):
            _flip_some(rng, p, q)
            if rng.random() < 0.03:  # a frame with no valid reading
                valid[:] = False
            frame = SensorFrame("d", k, p, q, valid.copy(), t_ns, has_position=has_position)
            before = stage.valid_frames
            rejected = stage.check(frame)
            counted = stage.valid_frames - before
            assert counted == int(bool(np.asarray(frame.valid).any())), (seed, k)
            kinds.add((counted, rejected > 0))
    # frames with and without a valid reading, and with rejections
    assert {(1, False), (0, False)} <= kinds and any(r for _, r in kinds), kinds


def _stamps(rng: np.random.Generator, count: int) -> list[int]:
    """Receive stamps: a frame period apart, bursts sharing one, some going backwards."""
    out, t = [], 10**9
    while len(out) < count:
        event = rng.random()
        if event < 0.15:
            out += [t] * int(rng.integers(2, 5))  # a burst of one read
        elif event < 0.2:
            out.append(t - int(rng.integers(1, 50_000_000)))  # backwards
        elif event < 0.22:
            out.append(out[-1] if out else t)  # the previous stamp again
        else:
            out.append(t)
        t += int(rng.integers(1, 40_000_000))
    return out[:count]


@pytest.mark.parametrize("seed", range(8))
def test_the_frame_period_is_the_frozen_stages(seed):
    rng = np.random.default_rng(seed)
    stages = [m.PlausibilityFilter(m.PlausibilityLimits(), FaultCounter("d"), "d")
              for m in (ref, new)]
    q = np.tile([1.0, 0.0, 0.0, 0.0], (3, 1))
    for k, t_ns in enumerate(_stamps(rng, 400)):
        if k in (150, 151, 300):
            for stage in stages:
                stage.reset()
        for stage in stages:
            stage.check(SensorFrame("d", k, np.zeros((3, 3)), q.copy(), np.ones(3, bool),
                                    t_ns))
        assert stages[0].period == stages[1].period, k
        assert stages[0]._t == stages[1]._t, k
        assert stages[0]._rates_t == stages[1]._rates_t, k
        assert stages[1]._window == len(stages[1]._recent), k


def _frame(name: str, k: int) -> SensorFrame:
    return SensorFrame(name, k, np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]),
                       np.ones(1, bool), k)


def test_put_hosted_leaves_the_handover_as_put_does():
    rng = np.random.default_rng(4)
    plain, hosted = FrameHandover(depth=3), FrameHandover(depth=3)
    try:
        hosted.start_hosting()  # this thread hosts: put would not wake either
        plain.start_hosting()
        for k in range(300):
            name = f"d{int(rng.integers(3))}"
            frame = _frame(name, k)
            plain.put(frame)
            hosted.put_hosted(frame)
            if rng.random() < 0.3:
                a, b = plain.take(), hosted.take()
                assert a.frames == b.frames
            assert plain.received == hosted.received
            assert plain.dropped == hosted.dropped
            assert not hosted._signalled
        assert sum(hosted.dropped.values()) > 0
        with pytest.raises(BlockingIOError):
            os.read(hosted.fd, 16)  # never woken
    finally:
        plain.close()
        hosted.close()


@pytest.fixture
def port():
    master, slave = os.openpty()
    tty.setraw(slave)
    name = os.ttyname(slave)
    link = SerialLink(name)
    os.close(slave)
    yield link, master
    link.close()
    os.close(master)


def test_the_direct_descriptor_goes_with_cancel_and_close(port):
    link, master = port
    holder, tap = link.direct_read()
    assert holder is link and tap is None
    assert link.direct_fd == link.fileno()
    os.write(master, b"\x81\x01")
    got = bytearray()

    def read_some() -> bool:
        with contextlib.suppress(BlockingIOError):
            got.extend(os.read(link.direct_fd, 16))
        return len(got) == 2

    assert wait_until(read_some, 10.0)
    assert bytes(got) == b"\x81\x01"
    link.cancel()
    assert link.direct_fd is None
    link.close()
    assert link.direct_fd is None


def test_the_proxy_offers_the_descriptor_with_its_recording_as_tap(port, tmp_path):
    link, _ = port
    config = DeviceConfig(name="f", model="flock", link={"port": link.port})
    recording = DeviceRecording(config, "serial", 1)
    proxy = recording.wrap(link)
    holder, tap = type(proxy).direct_read(proxy)
    assert holder is link and tap is recording
    assert not tap.tapped
    recording.start(tmp_path / "f.mcr")
    assert tap.tapped
    recording.stop()[1].close()
    assert not tap.tapped
    # a proxy of a proxy: its inner one has a tap already, no direct read
    assert type(proxy).direct_read(recording.wrap(proxy)) is None
