"""Helpers the FASTRAK and LIBERTY tests share: the worked byte vectors of the device pages,
a frame sink, a driver-on-simulator runner, capture record/replay runs, and the
byte-fault strategies of the decoder tests."""

from __future__ import annotations

import contextlib
import itertools
import queue
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from hypothesis import assume
from hypothesis import strategies as st

from mocapd.drivers.capture.format import Direction, open_capture
from mocapd.drivers.device import Device, DeviceState
from mocapd.simulators.pty_server import PtySerialServer
from mocapd.simulators.replay import SerialReplayDevice
from support import wait_until

INCH_M = 0.0254

# -- worked examples of docs/devices (decoder and simulator tests check the same bytes)

#: docs/devices/fastrak.md#fastrak-worked-examples, binary, O1,2,11,0, station 1:
#: x=10.5 in, y=-3.25, z=7.0, q=(1,0,0,0)
FASTRAK_BINARY_EXAMPLE = bytes.fromhex(
    "30 31 20 00 00 28 41 00 00 50 C0 00 00 E0 40 00 00 80 3F"
    " 00 00 00 00 00 00 00 00 00 00 00 00 20")
#: docs/devices/fastrak.md#fastrak-worked-examples, ASCII default list 2,4,1: same
#: position, az=90, el=0, roll=0
FASTRAK_ASCII_EXAMPLE = (b"01 " + b"  10.50" + b"  -3.25" + b"   7.00" + b"  90.00"
                         + b"   0.00" + b"   0.00" + b"\r\n")
#: docs/devices/liberty.md#liberty-worked-examples: O*,8,9,11,3,7, continuous, station 1
LIBERTY_EXAMPLE_CONTINUOUS = bytes.fromhex(
    "4C 59 01 43 00 00 28 00 3E E2 01 00 BD 73 00 00 00 00 00 00 00 00 20 41 00 00 20 C0"
    " 00 00 A0 40 00 00 80 3F 00 00 00 00 00 00 00 00 00 00 00 00")
#: docs/devices/liberty.md#liberty-worked-examples: default O*,2,4,1, single record
LIBERTY_EXAMPLE_SINGLE = bytes.fromhex(
    "4C 59 01 50 00 00 1A 00 00 00 20 41 00 00 20 C0 00 00 A0 40 00 00 B4 42 00 00 00 00"
    " 00 00 00 00 0D 0A")


# -- end to end ----------------------------------------------------------------------------

class Sink:
    """A device's frame callback that queues the frames for the test."""

    def __init__(self) -> None:
        self.frames: queue.Queue = queue.Queue()

    def __call__(self, frame) -> None:
        self.frames.put_nowait(frame)

    def collect(self, n: int, timeout: float = 60.0) -> list:
        """``n`` frames, or what came within ``timeout`` s (a deadline for a loaded
        machine; a passing test returns as soon as they are there)."""
        out, end = [], time.monotonic() + timeout
        while len(out) < n and time.monotonic() < end:
            try:
                out.append(self.frames.get(timeout=max(0.0, end - time.monotonic())))
            except queue.Empty:
                break
        return out


def same_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|cos| of half the angle between quaternions (1 = same rotation)."""
    return np.abs(np.sum(a * b, axis=-1))


def position_bits(position_m: np.ndarray) -> np.ndarray:
    """The float32 words a binary record carries for a position (inches)."""
    return (np.asarray(position_m) / INCH_M).astype(np.float32).view(np.uint32)


@contextlib.contextmanager
def running_devices(driver_cls: type, fast: dict[str, Any],
                    default_name: str) -> Iterator[Callable[..., tuple]]:
    """``run(sim, settings, name=..., **device_kw)`` starts ``sim`` and a ``Device`` of
    ``driver_cls`` on it (handshake waits ``fast``) and returns (device, driver, sink);
    everything started is stopped on exit."""
    started: list = []

    def run(sim: Any, settings: dict, name: str = default_name, **device_kw: Any) -> tuple:
        sim.start()
        sink = Sink()
        driver = driver_cls(name, {**fast, **settings})
        device = Device(driver, {"port": sim.path, "baudrate": sim.device.baudrate}, sink,
                        **{"watchdog_s": 1.0, "backoff": (0.05,), **device_kw})
        started.append((device, sim))
        device.start()
        return device, driver, sink

    try:
        yield run
    finally:
        for device, sim in started:
            device.stop()
            sim.stop()


def wait_until_not_continuous(sim: Any, timeout: float = 30.0) -> None:
    """Wait (polling the simulated device) until it stopped continuous output."""
    wait_until(lambda: not sim.device.continuous, timeout)


def stream_live(sim: Any, driver: Any, seconds: float, writer: Any) -> list:
    """Start ``sim`` and ``driver`` on it, let it stream ``seconds``, stop both and close
    the capture ``writer`` tapping the simulator; the frames the device delivered."""
    sim.start()
    live: queue.SimpleQueue = queue.SimpleQueue()
    device = Device(driver, {"port": sim.path}, live.put, watchdog_s=2.0, backoff=(0.5,))
    try:
        device.start()
        assert device.wait_for_state(DeviceState.STREAMING, 60.0)
        time.sleep(seconds)  # the length of the live session recorded
    finally:
        device.stop(3.0)
        sim.stop()
        writer.close()
    return [live.get() for _ in range(live.qsize())]


def decode_capture(path: Path, decoder: Any, starts_stream: Callable[[bytes], bool],
                   stop_command: bytes | None = None) -> list:
    """The device's bytes of capture ``path`` after the host's first command for which
    ``starts_stream`` is true, decoded by ``decoder``; with ``stop_command``, only up to
    the host's record that carries it. What the device sent after the stop is what a
    replay serves only once a host sends that stop, and how much of it was in flight
    when the live session stopped depends on timing."""
    recorded: list = []
    streaming = False
    for record in open_capture(path):
        if record.direction is Direction.HOST_TO_DEVICE:
            if streaming and stop_command is not None and stop_command in record.payload:
                break
            streaming = streaming or starts_stream(record.payload)
        elif streaming:
            recorded += decoder.feed(record.payload, 0)
    return recorded


def replay_capture(path: Path, driver: Any, expected_frames: int) -> tuple[list, Any]:
    """Replay capture ``path`` on a pty to ``driver`` until ``expected_frames`` came (or
    60 s passed: a deadline for a loaded machine); the frames and the replay's stats."""
    replay = SerialReplayDevice(path)
    server = PtySerialServer(replay).start()
    got: queue.SimpleQueue = queue.SimpleQueue()
    device = Device(driver, {"port": server.path}, got.put, watchdog_s=2.0, backoff=(0.5,))
    try:
        device.start()
        assert device.wait_for_state(DeviceState.STREAMING, 60.0)
        wait_until(lambda: got.qsize() >= expected_frames, 60.0)
    finally:
        device.stop(3.0)
        server.stop()
    return [got.get() for _ in range(got.qsize())], replay.stats


# -- byte faults ---------------------------------------------------------------------------

#: A position component in device units: none is smaller than a tracker resolves but zero
#: (smaller ones come only from a damaged word: ``polhemus_items.MIN_COMPONENT_M``).
coordinate = st.floats(-60.0, 60.0, allow_nan=False, width=32).map(
    lambda x: x if abs(x) >= 1e-6 else 0.0)
component = st.floats(-1.0, 1.0, allow_nan=False, width=32)


@st.composite
def poses(draw, n: int):
    """``n`` positions (device units) and unit quaternions (near-zero draws -> identity)."""
    pos = np.array(draw(st.lists(st.tuples(coordinate, coordinate, coordinate),
                                 min_size=n, max_size=n)), dtype=np.float64)
    quat = np.array(draw(st.lists(st.tuples(component, component, component, component),
                                  min_size=n, max_size=n)), dtype=np.float64)
    norm = np.linalg.norm(quat, axis=1, keepdims=True)
    quat = np.where(norm > 0.2, quat / np.where(norm > 0, norm, 1), [1.0, 0, 0, 0])
    return pos, quat


@st.composite
def spaced_faults(draw, kinds: list[str], size: int, records: int):
    """Faults (record, offset < ``size``, kind, value) in distinct records of ``records``,
    at least 3 apart, not in the first or last two."""
    count = draw(st.integers(1, 3))
    hit = sorted(draw(st.lists(st.integers(2, records - 3), min_size=count,
                               max_size=count, unique=True)))
    assume(all(b - a >= 3 for a, b in itertools.pairwise(hit)))
    return [(r, draw(st.integers(0, size - 1)), draw(st.sampled_from(kinds)),
             draw(st.integers(0, 255))) for r in hit]


def damage(records: list[bytes], faults) -> bytes:
    """The stream of ``records`` with each fault applied: drop the byte at the offset,
    insert ``value`` there, or flip bit ``value % 8`` of it."""
    out = [bytearray(r) for r in records]
    for record, offset, kind, value in faults:
        if kind == "drop":
            del out[record][offset]
        elif kind == "insert":
            out[record].insert(offset, value)
        else:  # flip bit value % 8
            out[record][offset] ^= 1 << (value % 8)
    return b"".join(bytes(r) for r in out)


def feed_in_chunks(decoder: Any, stream: bytes, chunk: int) -> list:
    """Frames of ``stream`` fed ``chunk`` bytes at a time (received_ns = offset), then
    the decoder's pending frames."""
    frames = []
    for i in range(0, len(stream), chunk):
        frames += decoder.feed(stream[i:i + chunk], i)
    return frames + decoder.flush()


def close_or_one_sign_flipped(q, q_true) -> bool:
    """Within the norm tolerance of the truth, or the truth with one component's sign
    flipped: a flipped sign bit keeps the norm (only a turn-rate check can see it)."""
    candidates = np.vstack([q_true, q_true * (1 - 2 * np.eye(4))])
    return bool((np.abs(candidates @ q) >= 1 - 1e-4).any())


def expected(pos, quat, k):
    """What record ``k`` should decode to: its float32 position in metres, its float32
    quaternion normalised."""
    p = pos[k].astype(np.float32).astype(np.float64) * INCH_M
    q = quat[k].astype(np.float32).astype(np.float64)
    return p, q / np.linalg.norm(q)
