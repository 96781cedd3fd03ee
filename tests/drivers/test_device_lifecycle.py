"""The Device life cycle against a small simulated tracker on a real pseudo-terminal.

The tracker answers ``I`` (initialise) with ``K``, streams ``F<n>\\n`` lines after ``S``
and stops on ``X`` (shutdown). The host reaches it through a symbolic link, as through
``/dev/serial/by-id/...``: unplugging closes the pty and removes the link, replugging
makes a new pty behind the same name.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import select
import threading
import time
import tty
from pathlib import Path

import pytest
from support import REPO, wait_until

from mocapd.drivers.device import Device, DeviceState
from mocapd.drivers.device_driver import DeviceDriver, DeviceError
from mocapd.drivers.frame import SensorFrame


@pytest.fixture(autouse=True)
def no_thread_left_behind():
    """Every thread a test starts (readers, simulators) has ended after it."""
    before = set(threading.enumerate())
    yield

    def extra() -> list[threading.Thread]:
        return [t for t in threading.enumerate() if t not in before and t.is_alive()]

    assert wait_until(lambda: not extra(), 30.0), \
        f"threads left running: {[t.name for t in extra()]}"


class FakeTracker:
    """A simulated serial tracker served from the master side of a pty."""

    def __init__(self, link_path: Path, rate_hz: float = 100.0) -> None:
        self.link_path = link_path
        self.period = 1.0 / rate_hz
        self.received = bytearray()
        self.stalled = False  # hung: sends nothing until the next ``I``
        self.mute = False  # does not answer ``I``
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._master: int | None = None
        self._slave: int | None = None

    def plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(master)
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        tmp = self.link_path.with_suffix(".new")
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.link_path)
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def unplug(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        with contextlib.suppress(FileNotFoundError):
            self.link_path.unlink()
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None

    def commands(self) -> bytes:
        with self._lock:
            return bytes(self.received)

    def _serve(self) -> None:
        master = self._master
        streaming = False
        seq = 0
        next_t = time.monotonic()
        while not self._stop.is_set():
            wait = max(0.0, next_t - time.monotonic()) if streaming else 0.05
            ready, _, _ = select.select([master], [], [], min(wait, 0.05))
            if ready:
                try:
                    data = os.read(master, 1024)
                except OSError:
                    data = b""
                with self._lock:
                    self.received += data
                for c in data:
                    if c == ord("I") and not self.mute:
                        streaming = False
                        self.stalled = False
                        self._send(b"K")
                    elif c == ord("S"):
                        streaming = True
                        next_t = time.monotonic()
                    elif c == ord("X"):
                        streaming = False
            now = time.monotonic()
            if streaming and now >= next_t:
                next_t += self.period
                if next_t < now:
                    next_t = now + self.period
                if not self.stalled:
                    self._send(b"F%d\n" % seq)
                    seq += 1

    def _send(self, data: bytes) -> None:
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self._master, data)


class LineDriver(DeviceDriver):
    """A driver for FakeTracker: handshake ``I``/``K``, frames are ``F...`` lines."""

    model = "test-lines"
    transport_kind = "serial"

    def __init__(self, name: str, settings=None) -> None:
        super().__init__(name, settings or {})
        self.initialised = 0
        self.shutdowns = 0
        self.init_delay = 0.0
        self.fail_reads = 0
        self._buffer = b""

    @property
    def sensor_count(self) -> int:
        return 1

    def initialise(self, link) -> None:
        self.initialised += 1
        self._buffer = b""
        link.reset_input_buffer()
        link.write(b"I")
        deadline = time.monotonic() + 1.0 + self.init_delay
        answer = b""
        while time.monotonic() < deadline:
            answer += link.read(64, 0.05)
            if b"K" in answer and time.monotonic() > deadline - 1.0:
                return
        raise DeviceError(f"{self.name}: no answer to I")

    def start_streaming(self, link) -> None:
        link.write(b"S")

    def read_frames(self, link, timeout: float) -> list[SensorFrame]:
        if self.fail_reads:
            self.fail_reads -= 1
            raise RuntimeError("decoder bug")
        self._buffer += link.read(4096, timeout)
        *lines, self._buffer = self._buffer.split(b"\n")
        frames = []
        for line in lines:
            if line.startswith(b"F"):
                frame = SensorFrame.empty(self.name, 1)
                frame.position[:] = 0.0
                frame.valid[:] = True  # a record of the fake tracker is a valid reading
                frame.received_ns = link.received_ns
                frame.extras["n"] = int(line[1:])
                frames.append(frame)
            else:
                self.faults.count("bad_record", repr(line))
        return frames

    def shutdown(self, link) -> None:
        self.shutdowns += 1
        link.write(b"X")


class FrameSink:
    """Collects frames with their arrival times; waits without spinning."""

    def __init__(self) -> None:
        self.frames: list[SensorFrame] = []
        self.times: list[float] = []
        self._cond = threading.Condition()

    def __call__(self, frame: SensorFrame) -> None:
        with self._cond:
            self.frames.append(frame)
            self.times.append(time.monotonic())
            self._cond.notify_all()

    def wait_for(self, count: int, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: len(self.frames) >= count, timeout)

    def __len__(self) -> int:
        with self._cond:
            return len(self.frames)


class StateLog:
    def __init__(self) -> None:
        self.changes: list[tuple[str, str, str]] = []
        self._lock = threading.Lock()

    def __call__(self, device, old, new, reason) -> None:
        with self._lock:
            self.changes.append((str(old), str(new), reason))

    def states(self) -> list[str]:
        with self._lock:
            return [new for _, new, _ in self.changes]


@pytest.fixture
def tracker(tmp_path):
    made: list[FakeTracker] = []

    def make(name: str = "tracker") -> FakeTracker:
        t = FakeTracker(tmp_path / f"ttyUSB-{name}")
        t.plug()
        made.append(t)
        return t

    yield make
    for t in made:
        if t._master is not None:
            t.unplug()


@pytest.fixture
def devices():
    started: list[Device] = []
    yield started
    for d in started:
        d.stop(2.0)


def _device(devices, tracker: FakeTracker, name: str = "dev", **kwargs):
    driver = LineDriver(name)
    sink = FrameSink()
    states = StateLog()
    kwargs.setdefault("backoff", (0.05, 0.1))
    device = Device(driver, {"port": str(tracker.link_path)}, sink, on_state=states,
                    **kwargs)
    devices.append(device)
    return device, driver, sink, states


def test_frames_flow_with_contiguous_sequence_and_stats(tracker, devices):
    t = tracker()
    device, _driver, sink, states = _device(devices, t)
    device.start()
    assert sink.wait_for(120, 60.0)  # more than the one-second rate window
    stats = device.stats()
    assert stats.state == "streaming"
    # frames of the last second: at most the tracker's 100 Hz (fewer on a loaded host,
    # whose tracker drops late frames; how many is a figure of make bench)
    assert 0 < stats.rate_hz <= 130
    assert stats.last_frame_age_s is not None and stats.last_frame_age_s >= 0
    seqs = [f.sequence for f in list(sink.frames)]
    assert seqs == list(range(len(seqs)))
    assert all(f.decoded_ns >= f.received_ns > 0 for f in sink.frames[:40])
    assert states.states()[:3] == ["opening", "initialising", "streaming"]
    assert stats.resets == 0 and stats.faults == {}


def test_stop_calls_shutdown_and_joins(tracker, devices):
    t = tracker()
    device, driver, sink, _states = _device(devices, t)
    device.start()
    assert sink.wait_for(5, 60.0)
    assert device.stop(timeout=30.0) is True
    assert driver.shutdowns == 1
    assert wait_until(lambda: t.commands().endswith(b"X"))
    assert device.state == DeviceState.STOPPED
    assert not device._thread.is_alive()
    n = len(sink)
    time.sleep(0.1)  # a window in which nothing may come any more
    assert len(sink) == n


def test_watchdog_reinitialises_a_stalled_device(tracker, devices):
    t = tracker()
    device, driver, sink, states = _device(devices, t, watchdog_s=0.3)
    device.start()
    assert sink.wait_for(10, 60.0)
    t.stalled = True
    assert device.wait_for_state(DeviceState.RESETTING, 60.0)
    n = len(sink)
    assert sink.wait_for(n + 10, 60.0), "frames did not come back after the reset"
    assert driver.initialised == 2
    stats = device.stats()
    assert stats.faults.get("watchdog") == 1
    assert stats.resets == 1
    reasons = [r for _, new, r in states.changes if new == "resetting"]
    assert reasons and "watchdog" in reasons[0]
    seqs = [f.sequence for f in list(sink.frames)]
    assert seqs == list(range(len(seqs)))


def test_unplug_waits_for_port_and_replug_streams_again(tracker, devices):
    t = tracker()
    device, _driver, sink, states = _device(devices, t)
    device.start()
    assert sink.wait_for(10, 60.0)
    t.unplug()
    assert device.wait_for_state(DeviceState.WAITING_FOR_PORT, 60.0)
    # failed reopen attempts with back-off
    assert wait_until(lambda: device.stats().faults.get("open_failed", 0) >= 1, 60.0)
    assert device.state in (DeviceState.WAITING_FOR_PORT, DeviceState.OPENING)
    faults = device.stats().faults
    assert faults.get("link_lost") == 1
    assert faults.get("open_failed", 0) >= 1
    n = len(sink)
    t.plug()
    assert device.wait_for_state(DeviceState.STREAMING, 60.0)
    assert sink.wait_for(n + 10, 60.0)
    after = states.states()
    i = after.index("waiting_for_port")
    assert "streaming" in after[i:]
    assert "port lost" in next(r for _, new, r in states.changes if new == "waiting_for_port")


def test_missing_port_at_start_waits_then_streams(tracker, devices):
    t = tracker()
    t.unplug()
    device, _driver, sink, _states = _device(devices, t)
    device.start()
    assert device.wait_for_state(DeviceState.WAITING_FOR_PORT, 60.0)
    assert "no such port" in device.stats().reason
    t.plug()
    assert sink.wait_for(5, 60.0)
    assert "no such port" in device.stats().last_error


def test_a_resetting_device_never_delays_another(tracker, devices):
    ta, tb = tracker("a"), tracker("b")
    dev_a, driver_a, sink_a, _ = _device(devices, ta, "a", watchdog_s=0.2)
    dev_b, _driver_b, sink_b, _ = _device(devices, tb, "b", watchdog_s=0.2)
    dev_a.start()
    dev_b.start()
    assert sink_a.wait_for(10, 60.0) and sink_b.wait_for(10, 60.0)
    driver_a.init_delay = 1.5  # a long handshake, as a FASTRAK ^Y reset
    ta.stalled = True
    assert dev_a.wait_for_state(DeviceState.INITIALISING, 60.0)
    t_reset = time.monotonic()
    assert dev_a.wait_for_state(DeviceState.STREAMING, 60.0)
    t_back = time.monotonic()
    assert t_back - t_reset > 1.4
    times = [x for x in list(sink_b.times) if t_reset - 0.3 <= x <= t_back]
    gaps = [b - a for a, b in itertools.pairwise(times)]
    assert len(times) > 20
    # b streams at 100 Hz; had a's reset blocked it, the gap would be about 1.5 s (a
    # loaded machine may delay it now and then, never by a whole handshake).
    assert max(gaps) < 1.0, f"device b stalled {max(gaps):.3f} s while a was resetting"
    assert dev_b.stats().resets == 0


def test_stop_during_a_long_handshake_cancels_the_link(tracker, devices):
    t = tracker()
    t.mute = True
    device, driver, _sink, _states = _device(devices, t)
    driver.init_delay = 10.0
    device.start()
    assert device.wait_for_state(DeviceState.INITIALISING, 60.0)
    assert device.stop(timeout=5.0) is True  # not the 10 s handshake: it was cancelled
    assert device.state == DeviceState.STOPPED


def test_failed_handshake_retries_with_backoff(tracker, devices):
    t = tracker()
    t.mute = True
    device, driver, sink, _states = _device(devices, t, backoff=(0.05,))
    device.start()
    assert device.wait_for_state(DeviceState.RESETTING, 60.0)
    assert device.stats().faults.get("device_error") == 1
    t.mute = False
    assert sink.wait_for(5, 60.0)
    assert driver.initialised >= 2


def test_consumer_and_driver_exceptions_are_counted_not_fatal(tracker, devices):
    t = tracker()
    driver = LineDriver("dev")
    calls = {"n": 0}
    got = FrameSink()

    def flaky(frame):
        calls["n"] += 1
        if calls["n"] % 2:
            raise ValueError("consumer bug")
        got(frame)

    device = Device(driver, {"port": str(t.link_path)}, flaky, backoff=(0.05,))
    devices.append(device)
    device.start()
    assert got.wait_for(5, 60.0)
    assert device.stats().faults["consumer_error"] >= 5
    driver.fail_reads = 1
    assert device.wait_for_state(DeviceState.RESETTING, 60.0)
    n = len(got)
    assert got.wait_for(n + 5, 60.0)
    assert device.stats().faults["driver_error"] == 1


def test_bad_link_settings_stop_the_device(devices):
    device = Device(LineDriver("dev"), {"port": "loop://", "parity": "Q"}, FrameSink())
    devices.append(device)
    device.start()
    assert device.wait_for_state(DeviceState.STOPPED, 60.0)
    assert "parity" in device.stats().reason.lower() or "bad" in device.stats().reason
    assert device.stats().faults.get("link_settings") == 1


def test_link_wrapper_sees_every_link(tracker, devices):
    t = tracker()
    wrapped = []

    class Tap:
        def __init__(self, link):
            self.link = link
            self.rx = bytearray()
            self.tx = bytearray()
            wrapped.append(self)

        def __getattr__(self, name):
            return getattr(self.link, name)

        def read(self, size, timeout):
            data = self.link.read(size, timeout)
            self.rx += data
            return data

        def write(self, data):
            self.tx += data
            self.link.write(data)

    device, _driver, sink, _ = _device(devices, t, link_wrapper=Tap, watchdog_s=0.3)
    device.start()
    assert sink.wait_for(5, 60.0)
    t.stalled = True
    assert device.wait_for_state(DeviceState.RESETTING, 60.0)
    assert device.wait_for_state(DeviceState.STREAMING, 60.0)
    device.stop(2.0)
    assert len(wrapped) == 2
    assert wrapped[0].tx.startswith(b"IS") and b"F0\n" in wrapped[0].rx
    assert wrapped[1].tx.endswith(b"X")


def test_stop_from_the_frame_callback_does_not_deadlock(tracker, devices):
    t = tracker()
    holder: dict = {}
    done = threading.Event()

    def on_frame(frame):
        if frame.sequence == 3:
            holder["device"].stop()
            done.set()

    device = Device(LineDriver("dev"), {"port": str(t.link_path)}, on_frame)
    holder["device"] = device
    devices.append(device)
    device.start()
    assert done.wait(3.0)
    assert device.wait_for_state(DeviceState.STOPPED, 60.0)
    assert device.driver.shutdowns == 1


def test_a_failing_link_wrapper_is_reported(tracker, devices):
    t = tracker()

    def wrapper(link):
        raise ValueError("capture records serial traffic, not this")

    device = Device(LineDriver("dev"), {"port": str(t.link_path)}, FrameSink(),
                    link_wrapper=wrapper)
    devices.append(device)
    device.start()
    assert device.wait_for_state(DeviceState.STOPPED, 60.0)
    stats = device.stats()
    assert stats.faults.get("internal_error") == 1
    assert "capture records serial traffic" in stats.last_error


def test_docs_name_every_state_and_life_cycle_fault_kind():
    import re

    root = REPO
    docs = (root / "docs" / "devices.md").read_text()
    source = (root / "drivers" / "device.py").read_text()
    kinds = set(re.findall(r'faults\.count\("([a-z_]+)"', source))
    kinds |= set(re.findall(r'"([a-z_]+)" if isinstance\(exc, DeviceError\) else "([a-z_]+)"',
                            source)[0])
    assert {"watchdog", "link_lost", "open_failed", "device_error", "link_error"} <= kinds
    for kind in kinds:
        assert f"| `{kind}` |" in docs, f"fault kind {kind} missing from docs/devices.md"
    for state in DeviceState:
        assert f"`{state}`" in docs, f"state {state} missing from docs/devices.md"
    from mocapd.drivers import registry

    for model in registry.registered_models():
        assert f"](devices/{model}.md)" in docs, f"no link to the {model} page"
        assert (root / "docs" / "devices" / f"{model}.md").is_file(), f"{model}.md missing"


def test_fault_index_lists_every_kind_the_drivers_count():
    import re
    from importlib import import_module

    root = REPO
    docs = (root / "docs" / "devices.md").read_text()
    index = docs[docs.index("## Fault kinds"):docs.index("## Plugins")]
    listed = set(re.findall(r"`([a-z_]+)`", index))
    counted: set[str] = set()
    for path in (root / "drivers").rglob("*.py"):
        counted |= set(re.findall(r'faults\.count\(\s*"([a-z_]+)"', path.read_text()))
    for module in ("mocapd.drivers.xsens.codec", "mocapd.drivers.hydra.codec"):
        try:
            counted |= set(getattr(import_module(module), "FAULT_KINDS", ()))
        except ImportError:
            continue
    missing = sorted(counted - listed)
    assert not missing, f"fault kinds missing from the index in docs/devices.md: {missing}"



def test_frames_without_a_valid_reading_do_not_feed_the_watchdog(tracker, devices):
    """A tracker that streams only invalid readings (every sensor lost or rejected) is
    reset by the watchdog like a silent one; the frames still reach the consumer."""

    class InvalidReadings(LineDriver):
        def read_frames(self, link, timeout):
            frames = super().read_frames(link, timeout)
            for frame in frames:
                frame.valid[:] = False
            return frames

    t = tracker()
    sink = FrameSink()
    device = Device(InvalidReadings("inv"), {"port": str(t.link_path)}, sink,
                    watchdog_s=0.3, backoff=(0.05,))
    devices.append(device)
    device.start()
    assert sink.wait_for(5, 60.0)
    assert wait_until(lambda: device.stats().resets >= 1, 60.0)
    stats = device.stats()
    assert stats.resets >= 1 and "no valid reading" in stats.last_error
