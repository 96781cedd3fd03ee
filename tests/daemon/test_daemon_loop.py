"""The frame hand-over and the daemon loop, in process (frames injected, no device)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from mocapd.daemon.config import (
    ActionConfig,
    AgentConfig,
    Config,
    DaemonSettings,
)
from mocapd.daemon.frames import FrameHandover
from mocapd.daemon.service import Service
from mocapd.drivers.frame import SensorFrame
from mocapd.mocap.calibration import Calibration
from mocapd.mocap.placement import load_profile
from mocapd.protocol import Subscriber
from mocapd.rotations import rotvec_to_quat

SENSORS = 12


def _frame(device: str = "sim", seq: int = 0, angle: float = 0.0) -> SensorFrame:
    pos = np.zeros((SENSORS, 3))
    pos[:, 1] = np.linspace(0.2, 1.6, SENSORS)
    quat = np.tile(rotvec_to_quat(np.array([0.0, angle, 0.0])), (SENSORS, 1))
    now = time.monotonic_ns()
    return SensorFrame(device=device, sequence=seq, position=pos, orientation=quat,
                       valid=np.ones(SENSORS, dtype=bool), received_ns=now, decoded_ns=now)


def _calibration_file(tmp_path) -> str:
    profile = load_profile("default-12")
    cal = Calibration(segments=profile.segments,
                      offsets=np.tile([1.0, 0.0, 0.0, 0.0], (SENSORS, 1)),
                      location_offset=np.zeros(3), pelvis_height=1.0)
    path = tmp_path / "cal.json"
    cal.save(path)
    return str(path)


def _config(tmp_path, *, rate: float = 50.0, live: bool = True, depth: int = 8,
            breathing: bool = False) -> Config:
    actions = []
    if live:
        actions.append(ActionConfig(kind="live-mocap", name="live", start=True, duration=0.0,
                                    params={"devices": ["sim"],
                                            "calibration": _calibration_file(tmp_path)}))
    if breathing:
        actions.append(ActionConfig(kind="breathing", name="breath", start=True, mode="added"))
    daemon = DaemonSettings(control="tcp://127.0.0.1:*", publish="tcp://127.0.0.1:*",
                            rate=rate, status_interval=0.2, handover_depth=depth)
    return Config(daemon=daemon, agents=[AgentConfig(name="alice", actions=actions)])


@pytest.fixture
def service_factory():
    started: list[Service] = []

    def make(config: Config) -> Service:
        service = Service(config).start()
        started.append(service)
        return service

    yield make
    for service in started:
        service.stop()


def _postures(sub: Subscriber, seconds: float) -> list:
    out = []
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        msg = sub.recv(left)
        if msg is not None and msg.kind == "posture":
            out.append(msg)
    return out


# --------------------------------------------------------------------------- hand-over


def test_handover_keeps_the_newest_frames_and_counts_the_dropped():
    h = FrameHandover(depth=3)
    try:
        for i in range(10):
            h.put(_frame(seq=i))
        batch = h.take()
        assert [f.sequence for f in batch.frames["sim"]] == [7, 8, 9]
        assert h.dropped == {"sim": 7} and h.received == {"sim": 10}
        assert h.take().frames == {}
    finally:
        h.close()


def test_handover_wakes_the_poller_once_and_never_blocks():
    import select

    h = FrameHandover(depth=2)
    try:
        assert not select.select([h.fd], [], [], 0)[0]
        t0 = time.perf_counter()
        for i in range(20_000):  # more than a pipe holds: only one byte is written
            h.put(_frame(seq=i))
        elapsed = time.perf_counter() - t0
        assert select.select([h.fd], [], [], 0)[0]
        assert len(h.take().frames["sim"]) == 2
        assert not select.select([h.fd], [], [], 0)[0]
        assert elapsed < 5.0
        h.notify()
        assert select.select([h.fd], [], [], 0)[0] and h.take().states_changed
    finally:
        h.close()


def test_handover_from_many_threads_loses_nothing_below_its_depth():
    h = FrameHandover(depth=1000)
    try:
        def produce(dev: str) -> None:
            for i in range(200):
                h.put(_frame(device=dev, seq=i))

        threads = [threading.Thread(target=produce, args=(f"d{k}",)) for k in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        batch = h.take()
        assert {d: [f.sequence for f in fs] for d, fs in batch.frames.items()} == {
            f"d{k}": list(range(200)) for k in range(4)}
        assert h.total_dropped() == 0
    finally:
        h.close()


# --------------------------------------------------------------------------- loop


def test_agent_without_frames_publishes_at_the_configured_rate(tmp_path, service_factory):
    config = _config(tmp_path, rate=50.0, live=False, breathing=True)
    config.daemon.publish_joints = False
    service = service_factory(config)
    with Subscriber(service.endpoints["publish"], agents=["alice"]) as sub:
        postures = _postures(sub, 1.0)
    rate = len(postures) / 1.0
    assert 35 <= rate <= 55, rate
    seqs = [m.seq for m in postures]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert all(m.stamps.receive_ns is None and m.stamps.publish_ns for m in postures)
    assert postures[-1].actions[0].name == "breath"
    assert all(m.joints is None for m in postures)  # publish_joints = false


def test_each_frame_evaluates_the_agent_at_once(tmp_path, service_factory):
    service = service_factory(_config(tmp_path, rate=5.0))
    with Subscriber(service.endpoints["publish"], agents=["alice"]) as sub:
        _postures(sub, 0.3)  # connect; skeleton; rate-driven postures
        sent = []
        for i in range(40):
            frame = _frame(seq=i, angle=0.01 * i)
            sent.append(frame.received_ns)
            service.inject(frame)
            time.sleep(0.01)
        postures = _postures(sub, 0.3)
    triggered = [m for m in postures if m.stamps.receive_ns is not None]
    assert [m.stamps.receive_ns for m in triggered] == sent
    # frame-driven: published within a few ms of the frame's arrival
    latency_ms = [(m.stamps.publish_ns - m.stamps.receive_ns) / 1e6 for m in triggered]
    assert np.median(latency_ms) < 5.0, latency_ms
    for m in triggered:
        s = m.stamps
        assert s.receive_ns <= s.decode_ns <= s.solve_ns <= s.blend_ns <= s.publish_ns
        assert s.sample_ns == s.receive_ns
    assert triggered[-1].actions[0].name == "live" and triggered[-1].actions[0].weight == 1.0
    assert triggered[-1].joints.shape == (142, 3)  # publish_joints defaults to true


def test_frames_queued_while_the_loop_is_busy_coalesce(tmp_path, service_factory):
    service = service_factory(_config(tmp_path, rate=5.0, depth=8))
    with Subscriber(service.endpoints["publish"], agents=["alice"]) as sub:
        _postures(sub, 0.3)
        coalesced_before = service.loop.stats.coalesced
        busy = threading.Event()
        service.handover.call_soon(lambda: (busy.set(), time.sleep(0.3)))
        assert busy.wait(2.0)
        frames = [_frame(seq=i, angle=0.02 * i) for i in range(20)]
        for f in frames:
            service.inject(f)
        postures = [m for m in _postures(sub, 0.5) if m.stamps.receive_ns is not None]
    # one evaluation for the whole burst, at the newest frame; 12 dropped (depth 8)
    assert [m.stamps.receive_ns for m in postures] == [frames[-1].received_ns]
    assert service.loop.stats.coalesced - coalesced_before == 7
    assert service.handover.dropped["sim"] == 12
    status = service.call(service.loop.status_message)
    assert status.daemon.dropped >= 12


def test_a_device_slower_than_the_rate_gets_no_postures_between_its_frames(
        tmp_path, service_factory):
    service = service_factory(_config(tmp_path, rate=50.0))
    with Subscriber(service.endpoints["publish"], agents=["alice"]) as sub:
        _postures(sub, 0.2)
        for i in range(25):  # 20 Hz
            service.inject(_frame(seq=i))
            time.sleep(0.05)
        postures = _postures(sub, 0.3)
    driven = [i for i, m in enumerate(postures) if m.stamps.receive_ns is not None]
    assert len(driven) == 25
    between = [m for m in postures[driven[3]:driven[-1]] if m.stamps.receive_ns is None]
    assert len(between) <= 2, len(between)  # not 50 Hz on top of the 20 Hz frames


def test_a_silent_device_falls_back_to_the_rate_and_the_live_action_fades(
        tmp_path, service_factory):
    config = _config(tmp_path, rate=50.0)
    config.agents[0].actions[0].params["fade"] = 0.2
    config.agents[0].actions[0].params["stale"] = 0.05
    service = service_factory(config)
    with Subscriber(service.endpoints["publish"], agents=["alice"]) as sub:
        for i in range(20):
            service.inject(_frame(seq=i))
            time.sleep(0.01)
        after = _postures(sub, 0.8)
    idle = [m for m in after if m.stamps.receive_ns is None]
    assert len(idle) >= 25  # ~50 Hz without frames
    assert idle[-1].actions[0].weight < 0.05  # the live action's parts faded out


def test_loop_sleeps_when_idle(tmp_path, service_factory):
    import resource

    service = service_factory(_config(tmp_path, rate=10.0, live=False, breathing=True))
    time.sleep(0.2)
    before = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.monotonic()
    time.sleep(1.0)
    after = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    assert cpu / (time.monotonic() - t0) < 0.2, cpu  # a spinning loop would use a core
    assert 5 <= service.loop.loop_rate_hz <= 30


def test_an_agent_fed_by_several_devices_is_evaluated_on_its_first_devices_frames(
        tmp_path, service_factory):
    config = _config(tmp_path, rate=5.0)
    config.agents[0].actions[0].params["devices"] = ["sim", "sim-b"]
    service = service_factory(config)
    with Subscriber(service.endpoints["publish"], agents=["alice"]) as sub:
        _postures(sub, 0.3)
        first = []
        for i in range(20):
            a = _frame("sim", seq=i, angle=0.01 * i)
            first.append(a.received_ns)
            service.inject(a)
            time.sleep(0.005)
            service.inject(_frame("sim-b", seq=i))      # fed, but triggers nothing
            time.sleep(0.005)
        postures = _postures(sub, 0.3)
    triggered = [m.stamps.receive_ns for m in postures if m.stamps.receive_ns is not None]
    assert triggered == first
