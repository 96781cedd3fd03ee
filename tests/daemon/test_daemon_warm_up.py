"""The loop's warm-up (``[daemon] warm_up``): shortly before a frame-driven agent's next
device frame is due, the agent's frame (``Agent.rehearse``) and its posture's encoding run
again and are dropped. What subscribers get must not change; a warm-up runs only when
nothing happened since the agent's posture.
"""

from __future__ import annotations

import dataclasses
import time

import pytest
from test_daemon_loop import _config, _frame, _postures_until, _triggered_by

from mocapd.daemon.config import parse_config
from mocapd.daemon.loop import WARM_UP_LEAD_S
from mocapd.daemon.service import Service
from mocapd.protocol import Subscriber
from mocapd.tomlsource import TomlError

#: a tracker's frame interval
PERIOD = 1 / 64


def _pace(last: float) -> float:
    """Wait until a tracker's frame interval after ``last`` (the stimulus's pace, not a
    synchronisation); the time now."""
    time.sleep(max(0.0, last + PERIOD - time.monotonic()))
    return time.monotonic()


@pytest.fixture
def services():
    started: list[Service] = []
    yield started
    for service in started:
        service.stop()


def _service(tmp_path, started, warm_up: bool) -> Service:
    # (live mocap alone: another action's phase would start with each daemon; the
    # layered frame's rehearsals: tests/actions/test_rehearse.py. The lowest output
    # rate: a posture of the rate would come only after a pause of 1 s.)
    config = _config(tmp_path, rate=1.0)
    config.agents[0].actions[0].params.update(stale=60.0, fade=0.0)
    config.daemon.warm_up = warm_up
    service = Service(config).start()
    started.append(service)
    return service


def test_postures_are_those_of_a_daemon_without_warm_up(tmp_path, services):
    """The same frames, paced as a tracker's, into a daemon with the warm-up and one
    without: the same postures (bytes), frame by frame; warm-ups ran between them, at
    most one after each frame from the third on (the first gives no interval, the second
    is not yet the agent's usual frame). (How many: a posture published later than its
    next frame's warm-up time, as on a loaded machine, schedules none; the warm-up's
    time and conditions: test_a_warm_up_runs_only_when_nothing_happened_since_the_posture.)"""
    warm = _service(tmp_path, services, True)
    cold = _service(tmp_path, services, False)
    subs = [Subscriber(s.endpoints["publish"], agents=["alice"], topics=("posture",),
                       keep_all=True) for s in (warm, cold)]
    try:
        for sub in subs:
            _postures_until(sub, lambda out: len(out) >= 1)  # connected
        got: list[list] = [[], []]
        last = time.monotonic()
        for i in range(40):
            frame = _frame(seq=i, angle=0.01 * i)
            for service in (warm, cold):
                service.inject(frame)
            for sub, out in zip(subs, got, strict=True):
                out += [m for m in _postures_until(sub, _triggered_by(frame.received_ns))
                        if m.stamps.receive_ns is not None]
            last = _pace(last)
        mine, theirs = ({m.stamps.receive_ns: (m.dof.tobytes(), m.joints.tobytes(),
                                              m.body.gm_position.tobytes(),
                                              m.body.gm_quaternion.tobytes(),
                                              [(a.name, a.weight) for a in m.actions])
                         for m in out} for out in got)
        assert mine == theirs and len(mine) == 40
        assert [len(out) for out in got] == [40, 40]  # (one posture a frame, no more)
    finally:
        for sub in subs:
            sub.close()
    assert 0 < warm.loop.stats.rehearsals <= 40 - 2
    assert cold.loop.stats.rehearsals == 0 and not cold.loop._timers
    # (the count in status, for watch and ctl status)
    status = warm.call(warm.loop.status_message, 30.0)
    assert status.daemon.warm_ups == warm.call(lambda: warm.loop.stats.rehearsals, 30.0)


def test_the_agents_of_one_frame_get_one_warm_up_between_them(tmp_path, services):
    """Three agents driven by one device run the same code: one warm-up a frame warms it
    for them all (a rig of many agents pays for one)."""
    config = _config(tmp_path, rate=1.0)
    config.agents[0].actions[0].params.update(stale=60.0, fade=0.0)
    for name in ("bob", "carol"):
        config.agents.append(dataclasses.replace(config.agents[0], name=name))
    service = Service(config).start()
    services.append(service)
    with Subscriber(service.endpoints["publish"], topics=("posture",)) as sub:
        _postures_until(sub, lambda out: len(out) >= 3)  # connected
        last = time.monotonic()
        for i in range(30):
            frame = _frame(seq=i, angle=0.01 * i)
            service.inject(frame)
            # (every agent's posture of this frame: three postures with its receive time)
            _postures_until(sub, lambda out, ns=frame.received_ns: sum(
                m.stamps.receive_ns == ns for m in out) == 3)
            last = _pace(last)
    assert 0 < service.loop.stats.rehearsals <= 30 - 2  # (at most one a frame)


def test_a_warm_up_runs_only_when_nothing_happened_since_the_posture(tmp_path, services):
    service = _service(tmp_path, services, True)
    loop = service.loop
    with Subscriber(service.endpoints["publish"], agents=["alice"]) as sub:
        for i in range(3):
            frame = _frame(seq=i, angle=0.01 * i)
            service.inject(frame)
            _postures_until(sub, _triggered_by(frame.received_ns))

    def rehearsals_after(change) -> int:
        """On the loop thread: the warm-up marked now, after ``change``."""
        rt = loop.agents["alice"]
        mark = (rt.last_triggered, rt.agent.frames, loop._activity)
        before = loop.stats.rehearsals
        change(rt)
        loop._rehearse(rt, mark)
        return loop.stats.rehearsals - before

    assert service.call(lambda: rehearsals_after(lambda rt: None), 30.0) == 1
    assert service.call(lambda: rehearsals_after(
        lambda rt: setattr(loop, "_activity", loop._activity + 1)), 30.0) == 0
    assert service.call(lambda: rehearsals_after(
        lambda rt: rt.agent.update(rt.agent.time + 0.01)), 30.0) == 0
    assert service.call(lambda: rehearsals_after(  # (a timer may change an agent too)
        lambda rt: (loop.call_at(0.0, lambda: None), loop._run_timers(time.monotonic()))),
        30.0) == 0
    assert service.call(lambda: rehearsals_after(
        lambda rt: setattr(rt, "last_triggered", rt.last_triggered + 0.01)), 30.0) == 0
    # a frame's posture schedules the next warm-up: one timer, due before the next frame
    frame = _frame(seq=9, angle=0.2)
    service.inject(frame)
    with Subscriber(service.endpoints["publish"], agents=["alice"]) as sub:
        _postures_until(sub, lambda out: len(out) >= 1)

    def next_warm_up() -> float:
        """How long before the next frame is due (an interval after this one came) the
        warm-up a new posture schedules runs."""
        rt = loop.agents["alice"]
        rt.frame_interval, rt.last_triggered = PERIOD, None  # (a device at 64 Hz, paused)
        late = _frame(seq=10, angle=0.2)
        loop._publish_evaluation(rt, rt.agent.time, late, rt.agent.posture,
                                 time.monotonic_ns())
        due = max(at for at, _, _ in loop._timers)
        return late.received_ns * 1e-9 + rt.frame_interval - due

    assert service.call(next_warm_up, 30.0) == pytest.approx(WARM_UP_LEAD_S, abs=1e-6)


def test_warm_up_is_a_daemon_setting():
    base = '[[agents]]\nname = "a"\n'
    assert parse_config(base).daemon.warm_up is True
    assert parse_config('[daemon]\nwarm_up = false\n' + base).daemon.warm_up is False
    with pytest.raises(TomlError, match="warm_up"):
        parse_config('[daemon]\nwarm_up = "no"\n' + base)
