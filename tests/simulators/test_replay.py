"""Replay: a recorded session served back gives the host the same bytes at the same pace.

The pace is measured with the replays stepped in-process on a virtual clock
(``simulators.stepping``), where it is exact whatever the machine's load; over the real
transports (pty, SLCAN on a pty, the ``hid`` double) the tests check the bytes, and
that nothing comes before its recorded time.
"""

from __future__ import annotations

import logging
import math
import threading
import time

import can
import pytest
from support import wait_until
from support.tiny_device import TinyDevice

from mocapd.drivers.capture.can_log import CanCaptureWriter
from mocapd.drivers.capture.format import (
    CaptureHeader,
    CaptureWriter,
    Direction,
    HidKind,
    RecordType,
    encode_feature_request,
    open_capture,
)
from mocapd.drivers.capture.recorder import recording_wrapper
from mocapd.drivers.transports.can_link import CanLink
from mocapd.drivers.transports.hid_link import HidLink
from mocapd.drivers.transports.serial_link import SerialLink
from mocapd.simulators.hid_double import HidDouble
from mocapd.simulators.pty_server import PtySerialServer
from mocapd.simulators.replay import (
    AnchoredSchedule,
    CanReplayBus,
    HidReplayDevice,
    SerialReplayDevice,
    replay_to_bus,
    slcan_replay,
)
from mocapd.simulators.slcan import CanFrame, SlcanAdapter
from mocapd.simulators.stepping import CanBusStepper, SerialStepper, StepClock, SteppedSerialLink

H2D, D2H = Direction.HOST_TO_DEVICE, Direction.DEVICE_TO_HOST
STREAM_BYTES = 16 * 240  # ~0.33 s at 115200 baud


def read_n(link: SerialLink, n: int, timeout: float = 3.0) -> bytes:
    out = bytearray()
    end = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < end:
        out += link.read(n - len(out), 0.05)
    return bytes(out)


def host_session(path: str) -> tuple[bytes, float]:
    """The host side: handshake, stream, stop. Returns what it read and how long the
    stream took from the stream command to its last byte."""
    link = SerialLink(path, 115200)
    try:
        return _session(link)
    finally:
        link.close()


def _session(link, now=time.monotonic) -> tuple[bytes, float]:
    link.write(b"?")
    got = read_n(link, 3)
    link.write(b"ab")
    got += read_n(link, 2)
    t0 = now()
    link.write(b"S")
    got += read_n(link, STREAM_BYTES)
    took = now() - t0
    link.write(b"s")
    return got, took


def stepped_session(device) -> tuple[bytes, float]:
    """The host session against ``device`` stepped in-process on a virtual clock; the
    device then runs on until it has nothing left to send (the stream's tail)."""
    clock = StepClock()
    clock.go_virtual()
    link = SteppedSerialLink(SerialStepper(device, clock.now()), clock)
    got, took = _session(link, clock.now)
    while link.read(4096, 1.0):
        pass
    return got, took


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "tiny.mcr"
    header = CaptureHeader.new("tiny", "serial", {"baudrate": 115200})
    with PtySerialServer(TinyDevice(rate_hz=1000.0)) as srv, \
            recording_wrapper(path, header) as recorder:
        link = recorder(SerialLink(srv.path, 115200))
        got, took = _session(link)
        link.close()
    assert len(got) == 5 + STREAM_BYTES
    return path, got, took


def recorded_stream_time(path) -> float:
    records = [r for r in open_capture(path) if r.type is RecordType.SERIAL]
    start = next(r.t for r in records if r.direction is H2D and r.payload == b"S")
    return max(r.t for r in records if r.direction is D2H) - start


def test_replay_serves_the_recorded_bytes_at_the_recorded_pace(capture):
    path, recorded, _ = capture
    device = SerialReplayDevice(path)
    assert device.baudrate == 115200 and device.device_bytes == len(recorded)
    got, took = stepped_session(device)
    assert got == recorded
    assert device.finished
    assert device.stats.host_mismatches == 0 and device.stats.host_items_matched == 4
    assert took == pytest.approx(recorded_stream_time(path), rel=0.01, abs=0.002)


def test_replay_over_a_pty_serves_the_recorded_bytes_never_early(capture, wait_until):
    path, recorded, _ = capture
    device = SerialReplayDevice(path)
    with PtySerialServer(device) as srv:
        got, took = host_session(srv.path)
        assert wait_until(lambda: device.finished)  # the tail after the stop command
    assert got == recorded
    assert device.stats.host_mismatches == 0
    # a loaded machine may serve late, never before the recorded time
    assert took >= recorded_stream_time(path) * 0.95 - 0.005


def test_replay_faster(capture):
    path, recorded, _ = capture
    expected = recorded_stream_time(path)
    device = SerialReplayDevice(path, speed=2.0)
    assert device.baudrate == 230400
    got, took = stepped_session(device)
    assert got == recorded
    assert took == pytest.approx(expected / 2, rel=0.01, abs=0.002)
    got, took = stepped_session(SerialReplayDevice(path, speed=math.inf))
    assert got == recorded
    assert took < expected / 4


def test_replies_wait_for_the_host_command(capture):
    path, recorded, _ = capture
    clock = StepClock()
    clock.go_virtual()
    link = SteppedSerialLink(SerialStepper(SerialReplayDevice(path), clock.now()), clock)
    # Nothing comes before the host asks, however long it waits.
    assert link.read(16, 10.0) == b""
    link.write(b"?")
    assert read_n(link, 3) == recorded[:3]
    assert link.read(16, 0.1) == b""


def test_host_divergence_is_counted(capture, caplog):
    path, recorded, _ = capture
    device = SerialReplayDevice(path)
    with caplog.at_level(logging.WARNING), PtySerialServer(device) as srv:
        link = SerialLink(srv.path, 115200)
        try:
            link.write(b"!")  # recorded: "?"
            assert read_n(link, 3) == recorded[:3]  # anchored by byte count anyway
        finally:
            link.close()
    assert device.stats.host_mismatches == 1
    assert "host diverges from the capture at host byte 0" in caplog.text


def test_schedule_keeps_order_across_segments():
    sched: AnchoredSchedule[str] = AnchoredSchedule(
        [[(0.0, "a")], [(0.5, "b"), (0.6, "c")], [(0.0, "d")]], speed=1.0)
    sched.start(10.0)
    assert sched.due(10.0) == ["a"]
    sched.anchor(0, 11.0)
    sched.anchor(1, 11.1)  # the host was faster than recorded: "d" waits for "c"
    assert sched.due(11.55) == ["b"]
    assert sched.due(11.6) == ["c", "d"]
    assert sched.finished
    with pytest.raises(ValueError):
        AnchoredSchedule([], speed=0)


def make_hid_capture(path) -> list[bytes]:
    header = CaptureHeader.new("hydra", "hid", {"vendor_id": 0x1532, "product_id": 0x0300})
    t0 = header.start_monotonic_ns
    reports = [bytes([i]) * 52 for i in range(20)]
    with CaptureWriter(path, header) as w:
        w.write_hid(H2D, HidKind.FEATURE_GET, encode_feature_request(0, 91), t0 + 1_000_000)
        w.write_hid(D2H, HidKind.FEATURE_GET, bytes([0, 42] + [0] * 89), t0 + 2_000_000)
        w.write_hid(H2D, HidKind.FEATURE_SEND, bytes([0, 7]), t0 + 3_000_000)
        for i, report in enumerate(reports):  # 250 Hz after a 50 ms start
            w.write_hid(D2H, HidKind.INPUT, report, t0 + 3_000_000 + 50_000_000 + i * 4_000_000)
    return reports


def test_hid_replay_serves_the_reports_at_their_recorded_times(tmp_path):
    path = tmp_path / "hydra.mcr"
    reports = make_hid_capture(path)
    clock = StepClock()
    clock.go_virtual()
    device = HidReplayDevice(path, clock=clock.now)
    gone = threading.Event()
    clock.advance(1.0)
    assert device.read_report(0.0, gone) is None  # nothing before the host's commands
    assert device.get_feature(0, 91) == bytes([0, 42] + [0] * 89)
    t0 = clock.now()
    device.set_feature(bytes([0, 7]))
    got, times = [], []
    while len(got) < len(reports) and clock.now() - t0 < 2.0:
        clock.advance(0.0005)
        while (report := device.read_report(0.0, gone)) is not None:
            got.append(report)
            times.append(clock.now() - t0)
    assert got == reports
    assert times[0] == pytest.approx(0.050, abs=0.001)
    assert times[-1] - times[0] == pytest.approx(19 * 0.004, abs=0.001)
    assert device.finished and device.stats.host_mismatches == 0


def test_hid_replay_through_the_hidapi_double(tmp_path):
    path = tmp_path / "hydra.mcr"
    reports = make_hid_capture(path)
    double = HidDouble()
    device = HidReplayDevice(path)
    double.attach(device)
    link = HidLink(0x1532, 0x0300, hid_module=double)
    try:
        assert link.read(64, 100) == b""  # nothing before the host's commands
        assert link.get_feature_report(0, 91) == bytes([0, 42] + [0] * 89)
        t0 = time.monotonic()
        link.send_feature_report(bytes([0, 7]))
        got, times = [], []
        while len(got) < len(reports) and time.monotonic() - t0 < 60.0:
            r = link.read(64, 200)
            if r:
                got.append(r)
                times.append(time.monotonic() - t0)
    finally:
        link.close()
    assert got == reports
    assert times[0] >= 0.050 - 0.002  # late on a loaded machine, never early
    assert device.finished and device.stats.host_mismatches == 0


def make_can_capture(path) -> list[can.Message]:
    header = CaptureHeader.new("xsens-can", "can", {"bitrate": 1_000_000})
    t0 = header.start_monotonic_ns
    frames = [can.Message(arbitration_id=0x021, data=bytes([i] * 8), is_extended_id=False)
              for i in range(30)]
    with CanCaptureWriter(path, header) as w:
        w.write(can.Message(arbitration_id=0x7E0, data=b"\x01", is_extended_id=False), H2D,
                t0 + 1_000_000)
        for i, msg in enumerate(frames):  # 200 Hz, first 20 ms after the host frame
            w.write(msg, D2H, t0 + 21_000_000 + i * 5_000_000)
    return frames


def test_can_replay_puts_the_frames_on_the_bus_at_their_recorded_times(tmp_path):
    path = tmp_path / "xsens.log"
    frames = make_can_capture(path)
    bus = CanReplayBus(path)
    assert bus.bitrate == 1_000_000
    clock = StepClock()
    clock.go_virtual()
    stepper = CanBusStepper(bus)
    clock.advance(1.0)
    assert stepper.advance(clock.now()) == []  # the replay waits for the host's frame
    t0 = clock.now()
    stepper.send(CanFrame(0x7E0, b"\x01"), t0)
    got, times = [], []
    while len(got) < len(frames) and clock.now() - t0 < 2.0:
        for end, frame in stepper.advance(clock.advance(0.0005)):
            got.append(frame)
            times.append(end - t0)
    assert [(f.arbitration_id, f.data) for f in got] == [
        (m.arbitration_id, bytes(m.data)) for m in frames]
    assert times[0] == pytest.approx(0.020, abs=0.001)
    assert times[-1] - times[0] == pytest.approx(29 * 0.005, abs=0.001)
    assert bus.finished and bus.stats.host_mismatches == 0


def test_can_replay_through_the_slcan_adapter(tmp_path):
    path = tmp_path / "xsens.log"
    frames = make_can_capture(path)
    bus = CanReplayBus(path)
    with SlcanAdapter(bus) as adapter:
        link = CanLink("slcan", adapter.path, 1_000_000, sleep_after_open=0)
        try:
            assert link.recv(0.1) is None
            t0 = time.monotonic()
            link.send(can.Message(arbitration_id=0x7E0, data=b"\x01", is_extended_id=False))
            got, times = [], []
            while len(got) < len(frames) and time.monotonic() - t0 < 60.0:
                msg = link.recv(0.2)
                if msg is not None:
                    got.append(msg)
                    times.append(time.monotonic() - t0)
        finally:
            link.close()
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (m.arbitration_id, bytes(m.data)) for m in frames]
    assert times[0] >= 0.020 - 0.002  # late on a loaded machine, never early
    assert bus.finished and bus.stats.host_mismatches == 0


def test_replay_to_a_virtual_bus(tmp_path):
    path = tmp_path / "xsens.asc"
    frames = make_can_capture(path)
    channel = f"replay-{time.monotonic_ns()}"
    rx = can.Bus(interface="virtual", channel=channel)
    tx = can.Bus(interface="virtual", channel=channel)
    try:
        stop = threading.Event()
        t0 = time.monotonic()
        sent = replay_to_bus(path, tx, speed=4.0, stop=stop)
        took = time.monotonic() - t0
        got = [rx.recv(0.5) for _ in range(sent)]
    finally:
        rx.shutdown()
        tx.shutdown()
    assert sent == len(frames)
    assert [bytes(m.data) for m in got] == [bytes(m.data) for m in frames]
    # paced at 4x the recorded pace: a loaded machine may be slower, never faster
    assert took >= (0.021 + 29 * 0.005) / 4 - 0.002


# -- the real Flock driver against a replay of its own recorded session -----------------

FLOCK_FAST = {"point_wait_s": 0.05, "autoconfig_wait_s": 0.15, "status_wait_s": 0.05,
              "command_wait_s": 0.0, "reply_timeout_s": 1.0}


def moving_performer():
    import numpy as np

    from mocapd.rotations import rotvec_to_quat
    from mocapd.simulators.performer import SensorMount, VirtualPerformer, z_down_transmitter
    from mocapd.simulators.source import TrackSource

    times = np.linspace(0.0, 2.0, 201)
    phase = 2 * np.pi * times[:, None] / 2.0 + np.arange(3)[None, :]
    pos = np.stack([0.1 * np.cos(phase), 1.0 + 0.1 * np.sin(phase),
                    0.5 + 0.05 * np.arange(3)[None, :].repeat(len(times), 0)], axis=-1)
    rot = rotvec_to_quat(np.stack([0.3 * np.sin(phase), 0.2 * np.cos(phase),
                                   0.1 * phase], axis=-1))
    p_wt, q_wt = z_down_transmitter(position=(0.0, 1.0, 0.0), forward=(0.0, 0.0, 1.0))
    return VirtualPerformer(TrackSource(times, pos, rot), [SensorMount(i) for i in range(3)],
                            transmitter_position=p_wt, transmitter_orientation=q_wt,
                            hemisphere="front")


def run_flock(path: str, baudrate: int, seconds: float | None, link_wrapper=None,
              frames_wanted: int | None = None):
    import queue

    from mocapd.drivers.device import Device, DeviceState
    from mocapd.drivers.flock.driver import FlockDriver

    frames: queue.SimpleQueue = queue.SimpleQueue()
    driver = FlockDriver("flock", {**FLOCK_FAST, "birds": 3, "ert": True})
    device = Device(driver, {"port": path, "baudrate": baudrate}, frames.put,
                    watchdog_s=5.0, backoff=(0.2,), link_wrapper=link_wrapper)
    device.start()
    try:
        assert device.wait_for_state(DeviceState.STREAMING, 5.0), device.stats()
        if seconds is not None:
            time.sleep(seconds)  # the length of the live session recorded
        else:
            assert wait_until(lambda: frames.qsize() >= frames_wanted, 60.0), device.stats()
    finally:
        assert device.stop(3.0)
    out = []
    while not frames.empty():
        out.append(frames.get())
    return out, device


def test_flock_driver_decodes_exactly_the_recorded_frames_from_a_replay(tmp_path):
    import numpy as np

    from mocapd.simulators.flock import FlockSimulator

    path = tmp_path / "flock.mcr.gz"
    header = CaptureHeader.new("flock", "serial", {"baudrate": 115200, "birds": 3,
                                                   "ert": True}, sensor_count=3)
    sim = FlockSimulator(birds=3, ert=True, source=moving_performer(),
                         autoconfig_s=0.05).start()
    try:
        with recording_wrapper(path, header) as recorder:
            recorded, live = run_flock(sim.path, 115200, 0.6, link_wrapper=recorder)
    finally:
        sim.stop()
    assert len(recorded) > 30
    replay = SerialReplayDevice(path)
    with PtySerialServer(replay) as srv:
        replayed, device = run_flock(srv.path, 115200, None, frames_wanted=len(recorded))
        # the driver's shutdown commands reach the replay
        assert wait_until(lambda: replay.finished, 30.0), replay.stats
    assert replay.stats.host_mismatches == 0
    assert device.stats().faults == live.stats().faults
    assert len(replayed) == len(recorded)
    for a, b in zip(recorded, replayed, strict=True):
        np.testing.assert_array_equal(a.position, b.position)
        np.testing.assert_array_equal(a.orientation, b.orientation)
        np.testing.assert_array_equal(a.valid, b.valid)
    # The frames moved (a still source would make the comparison weak) and kept pace.
    assert np.ptp(np.stack([f.position for f in recorded]), axis=0).max() > 0.01
    # the replay's pace on the wall clock: late on a loaded machine, never early
    dt_rec = (recorded[-1].received_ns - recorded[0].received_ns) / (len(recorded) - 1)
    dt_rep = (replayed[-1].received_ns - replayed[0].received_ns) / (len(replayed) - 1)
    assert dt_rep >= 0.95 * dt_rec


def test_hydra_driver_decodes_exactly_the_recorded_frames_from_a_replay(tmp_path):

    import numpy as np

    from mocapd.drivers.hydra.driver import HydraDriver
    from mocapd.simulators.hydra import HydraSimulator
    from mocapd.simulators.source import TrackSource

    times = np.linspace(0.0, 2.0, 201)
    pos = np.zeros((len(times), 2, 3)) + [[-0.2, 0.1, -0.1], [0.2, 0.1, -0.1]]
    pos[:, :, 1] += 0.05 * np.sin(3 * times)[:, None]
    q = np.zeros((len(times), 2, 4))
    q[..., 0], q[..., 3] = np.cos(0.25 * times)[:, None], np.sin(0.25 * times)[:, None]
    sim = HydraSimulator(TrackSource(times, pos, q, loop=False), mode_switch_s=0.1).start()
    fast = {"initial_wait": 0.1, "mode_switch_wait": 1.0}

    def run(hid_module, until, link_wrapper=None):
        driver = HydraDriver("hydra", fast)
        return _stream(driver, {**driver.link_settings(), "hid_module": hid_module}, until,
                       link_wrapper)

    path = tmp_path / "hydra.mcr"
    header = CaptureHeader.new("hydra", "hid", {"vid": 0x1532, "pid": 0x0300,
                                                "vendor_id": 0x1532, "product_id": 0x0300})
    try:  # recorded until 60 frames came, however slow the machine
        with recording_wrapper(path, header) as recorder:
            recorded, live = run(sim.hid, lambda device: device.stats().frames >= 60,
                                 recorder)
    finally:
        sim.stop()
    assert len(recorded) > 50
    double = HidDouble()
    replay = HidReplayDevice(path)
    double.attach(replay)
    replayed, device = run(double, lambda _device: replay.remaining_reports == 0)
    assert replay.stats.host_mismatches == 0, replay.stats
    assert replay.finished
    assert device.stats().faults == live.stats().faults
    assert len(replayed) == len(recorded)
    for a, b in zip(recorded, replayed, strict=True):
        np.testing.assert_array_equal(a.position, b.position)
        np.testing.assert_array_equal(a.orientation, b.orientation)
    assert np.ptp(np.stack([f.position for f in recorded]), axis=0).max() > 0.005


def test_xsens_driver_decodes_exactly_the_recorded_frames_from_a_can_replay(tmp_path):

    import numpy as np

    from mocapd.drivers.xsens.driver import XsensCanDriver
    from mocapd.simulators.source import TrackSource
    from mocapd.simulators.xsens_can import XsensCanSimulator

    times = np.linspace(0.0, 2.0, 201)
    angles = np.stack([times * 1.0, -times * 0.5], axis=1)
    q = np.zeros((len(times), 2, 4))
    q[..., 0], q[..., 1] = np.cos(angles / 2), np.sin(angles / 2)
    source = TrackSource(times, np.zeros((len(times), 2, 3)), q, loop=False)

    def run(channel, until, link_wrapper=None):
        driver = XsensCanDriver("mti", {"sensors": 2, "rate": 25.0})
        return _stream(driver, {"interface": "slcan", "channel": channel,
                                "bitrate": 1_000_000, "sleep_after_open": 0}, until,
                       link_wrapper)

    path = tmp_path / "mti.log"
    header = CaptureHeader.new("xsens-can", "can", {"bitrate": 1_000_000, "sensors": 2},
                               sensor_count=2)
    # 25 Hz: the decoder closes a sample whose messages span more than half a period
    # (20 ms here), so scheduling hiccups of a loaded machine do not split samples.
    with XsensCanSimulator(sensors=2, rate_hz=25.0, source=source) as sim, \
            recording_wrapper(path, header) as recorder:
        recorded, live = run(sim.path, lambda device: device.stats().frames >= 20, recorder)
    assert len(recorded) >= 20
    adapter = slcan_replay(path)
    bus = adapter.bus
    with adapter:  # the replay waits for the host to open the channel
        replayed, device = run(adapter.path, lambda _device: bus.remaining_frames == 0)
    assert bus.stats.host_mismatches == 0, bus.stats
    # A capture starts wherever the bus was when the link opened, usually in the middle
    # of a sample; which of those first frames the driver's listening handshake consumes
    # depends on timing, so both runs may count a partial first sample, nothing else.
    boundary = {"incomplete_sample", "orphan_quaternion", "missing_sensor"}
    for run_name, faults in (("replay", device.stats().faults), ("live", live.stats().faults)):
        assert set(faults) <= boundary and sum(faults.values()) <= 6, (run_name, faults)
    assert len(replayed) == len(recorded)
    for a, b in zip(recorded, replayed, strict=True):
        np.testing.assert_array_equal(a.orientation, b.orientation)
        np.testing.assert_array_equal(a.extras["sample_time_us"], b.extras["sample_time_us"])


def test_capture_recorded_on_the_simulator_side_replays_the_same(tmp_path, wait_until):
    path = tmp_path / "tap.mcr"
    header = CaptureHeader.new("tiny", "serial", {"baudrate": 115200})
    with CaptureWriter(path, header) as writer, \
            PtySerialServer(TinyDevice(rate_hz=1000.0), tap=writer.tap) as srv:
        live, live_took = host_session(srv.path)
        # the record in flight when streaming stopped
        device = srv.device
        assert wait_until(lambda: not device.streaming and srv.bytes_to_host
                          == 5 + TinyDevice.record_size * device.counter)
    device = SerialReplayDevice(path)
    got, took = stepped_session(device)
    # The tap saw every byte on the wire, including the tail after the stop command that
    # the host never read; the replay serves that too, at the pace it was tapped.
    assert device.finished and device.remaining_bytes == 0
    assert got == live
    assert took == pytest.approx(live_took, rel=0.05, abs=0.02)


def _stream(driver, link: dict, until, link_wrapper=None) -> tuple[list, object]:
    """Run ``driver`` on ``link`` until ``until(device)`` holds; its frames and the device."""
    import queue

    from mocapd.drivers.device import Device, DeviceState

    frames: queue.SimpleQueue = queue.SimpleQueue()
    device = Device(driver, link, frames.put, watchdog_s=5.0, backoff=(0.2,),
                    link_wrapper=link_wrapper)
    device.start()
    try:
        assert device.wait_for_state(DeviceState.STREAMING, 60.0), device.stats()
        assert wait_until(lambda: until(device), 60.0), device.stats()
    finally:
        assert device.stop(3.0)
    out = []
    while not frames.empty():
        out.append(frames.get())
    return out, device
