"""The frame hand-over and the daemon loop, in process (frames injected, no device)."""

from __future__ import annotations

import copy
import itertools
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
    """The postures received during ``seconds`` (a window that is itself the behaviour
    under test: what a subscriber sees while nothing else happens)."""
    out = []
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        msg = sub.recv(left)
        if msg is not None and msg.kind == "posture":
            out.append(msg)
    return out


def _postures_until(sub: Subscriber, done, timeout: float = 60.0) -> list:
    """Postures until ``done(postures so far)`` is true (the deadline only catches a loop
    that stopped; a loaded machine is slower, never a reason to fail)."""
    out: list = []
    deadline = time.monotonic() + timeout
    while not done(out):
        assert time.monotonic() < deadline, f"{len(out)} postures, condition not met"
        msg = sub.recv(0.5)
        if msg is not None and msg.kind == "posture":
            out.append(msg)
    return out


def _triggered_by(received_ns: int):
    """A ``done`` for :func:`_postures_until`: the posture of the frame received then."""
    return lambda out: any(m.stamps.receive_ns == received_ns for m in out)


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
        for i in range(20_000):  # more than a pipe holds: a put that wrote a byte each
            h.put(_frame(seq=i))  # time would block here once the pipe is full
        assert select.select([h.fd], [], [], 0)[0]
        assert len(h.take().frames["sim"]) == 2
        assert not select.select([h.fd], [], [], 0)[0]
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


def test_agent_without_frames_publishes_on_its_own_never_above_the_rate(tmp_path,
                                                                       service_factory):
    config = _config(tmp_path, rate=50.0, live=False, breathing=True)
    config.daemon.publish_joints = False
    service = service_factory(config)
    with Subscriber(service.endpoints["publish"], agents=["alice"]) as sub:
        postures = _postures_until(sub, lambda out: len(out) >= 25)
    seqs = [m.seq for m in postures]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert all(m.stamps.receive_ns is None and m.stamps.publish_ns for m in postures)
    # a fixed-rate schedule that skips missed slots: a late loop publishes less often,
    # never more (how close to 50 Hz a machine gets is a figure of make bench). The first
    # posture may come up to a period late (and its stamp an evaluation later still),
    # so n postures span at least n - 3 periods.
    span = (postures[-1].stamps.publish_ns - postures[0].stamps.publish_ns) / 1e9
    assert span >= (len(postures) - 3) / 50.0, span
    assert postures[-1].actions[0].name == "breath"
    assert all(m.joints is None for m in postures)  # publish_joints = false


def test_each_frame_evaluates_the_agent_at_once(tmp_path, service_factory):
    config = _config(tmp_path, rate=5.0)
    # frames come one posture apart, however long a loaded machine takes: none is stale,
    # and the live action is at full weight from its first frame
    config.agents[0].actions[0].params.update(stale=60.0, fade=0.0)
    service = service_factory(config)
    with Subscriber(service.endpoints["publish"], agents=["alice"]) as sub:
        _postures_until(sub, lambda out: len(out) >= 1)  # connected
        triggered, sent = [], []
        for i in range(20):
            frame = _frame(seq=i, angle=0.01 * i)
            sent.append(frame.received_ns)
            service.inject(frame)
            got = _postures_until(sub, _triggered_by(frame.received_ns))
            triggered += [m for m in got if m.stamps.receive_ns is not None]
    # one posture per frame, each stamped with its frame's receive time
    assert [m.stamps.receive_ns for m in triggered] == sent
    for m in triggered:
        s = m.stamps
        assert s.receive_ns <= s.decode_ns <= s.solve_ns <= s.blend_ns <= s.publish_ns
        assert s.sample_ns == s.receive_ns
    assert triggered[-1].actions[0].name == "live" and triggered[-1].actions[0].weight == 1.0
    assert triggered[-1].joints.shape == (142, 3)  # publish_joints defaults to true


def test_frames_queued_while_the_loop_is_busy_coalesce(tmp_path, service_factory):
    service = service_factory(_config(tmp_path, rate=5.0, depth=8))
    with Subscriber(service.endpoints["publish"], agents=["alice"]) as sub:
        _postures_until(sub, lambda out: len(out) >= 1)
        coalesced_before = service.loop.stats.coalesced
        busy, release = threading.Event(), threading.Event()
        service.handover.call_soon(lambda: (busy.set(), release.wait(30.0)))
        assert busy.wait(30.0)
        frames = [_frame(seq=i, angle=0.02 * i) for i in range(20)]
        for f in frames:
            service.inject(f)
        release.set()  # the loop comes back to 20 frames waiting
        postures = _postures_until(sub, _triggered_by(frames[-1].received_ns))
    # one evaluation for the whole burst, at the newest frame; 12 dropped (depth 8)
    assert [m.stamps.receive_ns for m in postures if m.stamps.receive_ns is not None] == [
        frames[-1].received_ns]
    assert service.loop.stats.coalesced - coalesced_before == 7
    assert service.handover.dropped["sim"] == 12
    status = service.call(service.loop.status_message, 30.0)
    assert status.daemon.dropped >= 12


def test_a_device_slower_than_the_rate_gets_no_postures_between_its_frames(
        tmp_path, service_factory):
    # After a frame-driven posture the loop holds the rate-driven one back for 1.5 of the
    # device's smoothed frame intervals. Whether a frame comes within that depends on the
    # machine's load; the rule does not: every interval between two frames that came
    # in time has no rate-driven posture.
    service = service_factory(_config(tmp_path, rate=50.0))
    with Subscriber(service.endpoints["publish"], agents=["alice"]) as sub:
        _postures_until(sub, lambda out: len(out) >= 1)
        for i in range(25):  # a 20 Hz device (its pace is the behaviour under test)
            frame = _frame(seq=i)
            service.inject(frame)
            time.sleep(0.05)
        postures = _postures_until(sub, _triggered_by(frame.received_ns))
    driven = [i for i, m in enumerate(postures) if m.stamps.receive_ns is not None]
    assert len(driven) == 25
    smoothed, in_time = 0.0, 0
    for a, b in itertools.pairwise(driven):
        gap = (postures[b].stamps.publish_ns - postures[a].stamps.publish_ns) / 1e9
        if smoothed and gap < 0.8 * 1.5 * smoothed:  # well within the hold
            in_time += 1
            between = [m for m in postures[a + 1:b] if m.stamps.receive_ns is None]
            assert not between, (gap, smoothed)  # not 50 Hz on top of the 20 Hz frames
        smoothed = gap if not smoothed else 0.9 * smoothed + 0.1 * gap
    assert in_time >= 5, in_time


def test_a_silent_device_falls_back_to_the_rate_and_the_live_action_fades(
        tmp_path, service_factory):
    config = _config(tmp_path, rate=50.0)
    config.agents[0].actions[0].params["fade"] = 0.2
    config.agents[0].actions[0].params["stale"] = 0.05
    service = service_factory(config)
    with Subscriber(service.endpoints["publish"], agents=["alice"]) as sub:
        _postures_until(sub, lambda out: len(out) >= 1)
        for i in range(20):
            frame = _frame(seq=i)
            service.inject(frame)
            _postures_until(sub, _triggered_by(frame.received_ns))

        def faded(out: list) -> bool:
            idle = [m for m in out if m.stamps.receive_ns is None]
            return len(idle) >= 10 and idle[-1].actions[0].weight < 0.05

        # the agent goes on at the rate without frames, and the live action's parts
        # fade out
        after = _postures_until(sub, faded)
    assert all(m.stamps.receive_ns is None for m in after[1:])


def test_loop_sleeps_when_idle(tmp_path, service_factory):
    # Idle but for a 10 Hz agent and 5 Hz status: the loop wakes for those, it does not
    # go round in between (a spinning loop would count thousands of iterations; a
    # loaded machine can only count fewer). Its CPU cost is a figure of make bench.
    service = service_factory(_config(tmp_path, rate=10.0, live=False, breathing=True))
    before = service.call(lambda: service.loop.stats.iterations, 30.0)
    t0 = time.monotonic()
    time.sleep(1.0)  # the idle second under test
    iterations = service.call(lambda: service.loop.stats.iterations, 30.0) - before
    elapsed = time.monotonic() - t0
    assert iterations <= 40 * elapsed, iterations
    assert service.loop.loop_rate_hz <= 40


def test_an_agent_fed_by_several_devices_is_evaluated_on_its_first_devices_frames(
        tmp_path, service_factory):
    config = _config(tmp_path, rate=5.0)
    config.agents[0].actions[0].params["devices"] = ["sim", "sim-b"]
    service = service_factory(config)
    with Subscriber(service.endpoints["publish"], agents=["alice"]) as sub:
        _postures_until(sub, lambda out: len(out) >= 1)
        first, postures = [], []
        for i in range(20):
            a = _frame("sim", seq=i, angle=0.01 * i)
            first.append(a.received_ns)
            service.inject(a)
            postures += _postures_until(sub, _triggered_by(a.received_ns))
            service.inject(_frame("sim-b", seq=i))      # fed, but triggers nothing
    triggered = [m.stamps.receive_ns for m in postures if m.stamps.receive_ns is not None]
    assert triggered == first


def test_agents_driven_by_one_frame_are_updated_as_one_batch_with_their_own_postures(
        tmp_path, service_factory, monkeypatch):
    # Three agents read one device: each frame evaluates them in one iteration, at one
    # time, so the loop updates them as one batch (update_agents: one FK step for the
    # three). Each agent's postures are those of its own updates offline, sequences
    # contiguous.
    import mocapd.daemon.loop as loop_module

    batches: list[int] = []
    batch_update = loop_module.update_agents

    def counting(agents, t):
        batches.append(len(agents))
        return batch_update(agents, t)

    monkeypatch.setattr(loop_module, "update_agents", counting)
    config = _config(tmp_path, rate=2.0, breathing=True)
    config.agents[0].actions[0].params.update(stale=60.0, fade=0.0)
    names = ["alice", "bob", "carol"]
    for name in names[1:]:
        agent = copy.deepcopy(config.agents[0])
        agent.name = name
        config.agents.append(agent)
    config.agents[2].actions = config.agents[2].actions[:1]  # carol: no breathing
    service = service_factory(config)
    frames = []
    for i in range(15):
        frame = _frame(seq=i)
        # each sensor turned its own way: the joints between them bend
        frame.orientation = np.array([rotvec_to_quat(np.array([0.0, 0.02 * i * k, 0.01 * k]))
                                      for k in range(SENSORS)])
        frames.append(frame)
    with Subscriber(service.endpoints["publish"], agents=names) as sub:
        _postures_until(sub, lambda out: {m.name for m in out} == set(names))  # connected
        postures = []
        for frame in frames:
            service.inject(frame)
            postures += _postures_until(
                sub, lambda out, ns=frame.received_ns: sum(
                    m.stamps.receive_ns == ns for m in out) == 3)
        gaps = dict(sub.gaps)
    assert 3 in batches
    assert all(gaps.get(f"posture.{n}", 0) == 0 for n in names)
    offline = Service(config)
    try:
        for name in names:
            mine = [m for m in postures if m.name == name]
            assert [m.seq for m in mine] == list(range(mine[0].seq, mine[0].seq + len(mine)))
            rt = offline.agents[name]
            agent, live = rt.agent, rt.consumers["live"]
            by_time = {m.stamps.receive_ns: m for m in mine if m.stamps.receive_ns}
            for frame in frames:
                live.feed(frame)
                posture = agent.update(max(frame.received_ns * 1e-9, agent.time or 0.0))
                published = by_time[frame.received_ns]
                np.testing.assert_allclose(published.dof, posture.dof, atol=2e-4)
                np.testing.assert_allclose(published.gm[:3, 3], posture.gm[:3, 3], atol=1e-5)
                np.testing.assert_allclose(published.joints,
                                           agent.kinematics.joint_positions(), atol=1e-4)
            assert np.ptp([by_time[f.received_ns].dof for f in frames], axis=0).max() > 0.1
    finally:
        offline.stop()
