"""The loop's methods rewritten for fewer calls per iteration and per evaluation give what
the frozen copies of ``reference_loop`` gave: the poll's timeout and the control credit,
the loop rate, what follows an agent's update (the posture's stamps and actions, the
agent's schedule, the status dirtiness), the hosted streams' reads, checks and hand-backs
and the control credit over a run, over many random fake loops."""

from __future__ import annotations

import copy
import math
import random
import threading
from collections import deque
from types import SimpleNamespace

import numpy as np
import pytest
import reference_loop as ref

from mocapd.animation.action import ActionState
from mocapd.daemon.loop import DaemonLoop, LoopStats
from mocapd.drivers.device import _ALWAYS_ASKED, HostedStream, _StopFlag

CASES = 3000
#: what ``time.monotonic_ns`` says while a case runs
NOW_NS = 5_000_000_000_000


class _Stream:
    """A hosted stream as the loop (and the frozen ``check``/``timeout_s``) see it: its
    watchdog due ``left_ns`` after :data:`NOW_NS`, the read scripted."""

    def __init__(self, fd: int, left_ns: int, stop: object, ended: bool, kept: bool,
                 fresh: bool, as_it_was: bool) -> None:
        self.fd = fd
        self.device = SimpleNamespace(watchdog_s=2.0)
        self.stalled = ""
        self._watchdog_ns = 2_000_000_000
        self._stop = stop
        self._flagged = isinstance(stop, _StopFlag)
        self.stop_flag = stop if self._flagged else _ALWAYS_ASKED
        self._ended = self.ended = ended
        self.watchdog_due_ns = NOW_NS + left_ns
        self._last_valid = self.watchdog_due_ns - self._watchdog_ns
        self._kept, self._fresh, self.fresh = kept, fresh, False
        self.as_it_was = as_it_was
        self.calls: list[str] = []

    def on_readable(self) -> bool:
        self.calls.append("read")
        self.fresh = self._kept and self._fresh
        return self._kept

    def rearm(self) -> None:
        self.calls.append("rearm")

    def check(self, now_ns: int) -> bool:
        self.calls.append("check")
        if self.as_it_was:
            return ref.stream_check(self, now_ns)
        return HostedStream.check(self, now_ns)  # type: ignore[arg-type]

    def timeout_s(self, now_ns: int) -> float:
        return ref.stream_timeout_s(self, now_ns)


def _stream_pair(rng: random.Random, fd: int) -> tuple[_Stream, _Stream]:
    left_ns = rng.choice([0, 1, -1, rng.randint(-500_000_000, 2_000_000_000)])
    stop = rng.choice([_StopFlag, threading.Event])()
    if rng.random() < 0.2:
        stop.set()
    args = (fd, left_ns, stop, rng.random() < 0.1, rng.random() < 0.9, rng.random() < 0.5)
    return _Stream(*args, as_it_was=True), _Stream(*args, as_it_was=False)


def _fake_timing(rng: random.Random) -> SimpleNamespace:
    """A loop as far as ``_timeout_ms`` and ``_control_wait`` look at it."""
    def value() -> float:
        return rng.choice([rng.uniform(0.0, 3.0), 1.0, 1.0005, 0.9995, -math.inf])

    agents = {
        f"a{i}": SimpleNamespace(due=rng.choice([value(), 1.0, 2.5]),
                                 skeleton_pending=rng.random() < 0.3,
                                 skeleton_sent_at=rng.choice([value(), -math.inf]))
        for i in range(rng.randint(0, 4))}
    control = None
    if rng.random() < 0.9:
        control = SimpleNamespace(pending=rng.choice([0, 0, 1, 7]))
    timers = sorted((rng.uniform(0.0, 3.0), i, None) for i in range(rng.choice([0, 0, 1, 3])))
    streams = {}
    for fd in range(rng.choice([0, 1, 2, 3])):
        streams[fd] = _stream_pair(rng, fd)[0]  # both views of a stream's watchdog
    budget = rng.choice([0.002, 0.0005])
    return SimpleNamespace(
        agents=agents, control=control, _timers=timers, _streams=streams,
        _status_due=rng.choice([value(), 1.2]), _status_dirty=rng.random() < 0.5,
        _last_status=rng.choice([value(), -math.inf]), control_budget_s=budget,
        _control_credit=rng.choice([budget, 0.0, -rng.uniform(0.0, 0.01),
                                    rng.uniform(0.0, budget)]),
        _credit_at=rng.uniform(0.0, 1.0))


def _bind(fake: SimpleNamespace, control_wait) -> SimpleNamespace:
    fake._control_wait = lambda now: control_wait(fake, now)
    return fake


def test_the_poll_timeout_and_the_control_credit_are_those_of_the_reference(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("time.monotonic_ns", lambda: NOW_NS)
    rng = random.Random(12)
    for _ in range(CASES):
        fake = _fake_timing(rng)
        now = rng.choice([1.0, rng.uniform(0.5, 2.5)])
        old = _bind(copy.copy(fake), ref._control_wait)
        new = _bind(copy.copy(fake), DaemonLoop._control_wait)
        expected = ref._timeout_ms(old, now)
        assert DaemonLoop._timeout_ms(new, now) == expected
        assert ref._timeout_ms_with_wait(_bind(copy.copy(fake), ref._control_wait),
                                         now) == expected
        assert (new._control_credit, new._credit_at) == (old._control_credit, old._credit_at)
        # as the loop runs them: the credit taken first (and handed over, now)
        old = _bind(copy.copy(fake), ref._control_wait)
        new = _bind(copy.copy(fake), DaemonLoop._control_wait)
        expected_wait = ref._control_wait(old, now)
        expected = ref._timeout_ms(old, now)
        wait = DaemonLoop._control_wait(new, now)
        assert wait == expected_wait
        assert DaemonLoop._timeout_ms(new, now, wait) == expected
        assert (new._control_credit, new._credit_at) == (old._control_credit, old._credit_at)


def test_a_full_control_credit_need_not_be_refilled() -> None:
    """The loop takes the control credit before each poll only when it is not full (a
    full one stays full): over random runs of polls and served requests, its waits and
    credits are those of taking it every time."""
    rng = random.Random(7)
    for _ in range(300):
        budget = rng.choice([0.002, 0.0005])
        old = SimpleNamespace(control_budget_s=budget, _control_credit=budget,
                              _credit_at=0.0)
        new = copy.copy(old)
        now = 0.0
        for _ in range(200):
            now += rng.choice([0.0, rng.uniform(0.0, 0.02), rng.uniform(0.0, 0.0005)])
            wait = ref._control_wait(old, now)
            assert (DaemonLoop._control_wait(new, now) if new._control_credit < budget
                    else 0.0) == wait
            assert new._control_credit == old._control_credit
            if wait == 0.0 and rng.random() < 0.4:  # iterate serves requests
                now += rng.uniform(0.0, 0.0001)
                assert DaemonLoop._control_wait(new, now) == ref._control_wait(old, now)
                spent = rng.uniform(0.0, 0.004)
                old._control_credit -= spent
                new._control_credit -= spent
            assert new._control_credit == old._control_credit


def _batch() -> SimpleNamespace:
    return SimpleNamespace(hosted=[], calls=[], states_changed=False, frames={}, stop=False)


def _iteration_loop(streams: dict[int, _Stream]) -> SimpleNamespace:
    """A loop as far as ``iterate`` looks at it with no agent, timer or request."""
    loop = SimpleNamespace(
        _streams=dict(streams), _rearm=[], unhosted=[], taken=0, agents={},
        control=SimpleNamespace(socket="control", pending=0),
        publisher=SimpleNamespace(socket="publisher"), scene=SimpleNamespace(links={}),
        _control_key="control", _publisher_key="publisher",
        _timers=[], _status_due=math.inf, _status_dirty=False, _last_status=0.0,
        period=math.inf, stats=LoopStats(), _activity=0)

    def take() -> SimpleNamespace:
        loop.taken += 1
        return _batch()

    def unhost(stream: _Stream) -> None:
        loop.unhosted.append(stream.fd)
        del loop._streams[stream.fd]

    loop.handover = SimpleNamespace(fd=-1, take=take)
    loop._unhost = unhost
    return loop


def test_the_hosted_streams_are_read_checked_and_handed_back_as_they_were(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """An iteration reads, checks and hands back hosted streams as the frozen
    ``_read_streams`` did (a stream not checked is one whose check would have passed);
    each stream read and kept is rearmed: at once when its read delivered nothing, after
    the iteration (the loop's ``_rearm``) when it delivered frames."""
    monkeypatch.setattr("time.monotonic_ns", lambda: NOW_NS)
    rng = random.Random(3)
    for _ in range(CASES):
        pairs = [_stream_pair(rng, fd) for fd in range(rng.choice([1, 1, 2, 3]))]
        events = {fd: 1 for fd in range(len(pairs)) if rng.random() < 0.7}
        if rng.random() < 0.2:
            events[-1] = 1  # the hand-over's pipe
        old = _iteration_loop({s.fd: s for s, _ in pairs})
        new = _iteration_loop({s.fd: s for _, s in pairs})
        fresh = ref._read_streams(old, events)
        DaemonLoop.iterate(new, 1.0, events)
        assert new.unhosted == old.unhosted
        assert new.taken == int(fresh or -1 in events)
        assert list(new._streams) == list(old._streams)
        for a, b in pairs:
            assert b.stalled == a.stalled
            assert b.fresh == a.fresh
            assert [c for c in b.calls if c == "read"] == [c for c in a.calls if c == "read"]
            if "check" not in b.calls:
                assert "check" not in a.calls or a.fd not in old.unhosted
            read_kept = "read" in b.calls and b._kept
            assert (b in new._rearm) == (read_kept and b.fresh)
            assert ("rearm" in b.calls) == (read_kept and not b.fresh)


def test_the_loop_rate_is_that_of_the_reference(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = random.Random(5)
    for _ in range(300):
        times = deque(sorted(rng.choice([rng.uniform(0.0, 3.0), 1.0, 2.0])
                             for _ in range(rng.randint(0, 40))))
        now = rng.choice([2.0, 3.0, rng.uniform(0.0, 4.0)])
        monkeypatch.setattr("time.monotonic", lambda now=now: now)
        fake = SimpleNamespace(_iteration_times=times)
        assert DaemonLoop.loop_rate_hz.fget(fake) == ref.loop_rate_hz(fake)


class _Recorder:
    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def posture(self, *args) -> bool:
        self.calls.append(args)
        return True


class _Trigger:
    """What the frozen ``_publish_evaluation`` took for a frame that triggered it."""

    def __init__(self, frame: object) -> None:
        self.frame = frame


class _Outputs:
    """An output hub (``wants`` and ``by_agent`` agreeing) recording the postures handed."""

    def __init__(self, alice: bool) -> None:
        self.by_agent = {"alice": ["an output"]} if alice else {"bob": ["an output"]}
        self.calls: list[tuple] = []

    def wants(self, agent: str) -> bool:
        return agent in self.by_agent

    def posture(self, *args) -> None:
        self.calls.append(args)


def _weight(rng: random.Random) -> object:
    return rng.choice([rng.uniform(-0.5, 1.5), 0.0, 1.0, -0.0, 0, 1, 2, math.nan,
                       np.float64(rng.uniform(0.0, 1.0)), np.float64(1.2)])


#: the fake posture's DOF and the fake kinematics' joints (told apart by identity)
_DOF, _JOINTS = object(), object()


def _fake_evaluation(rng: random.Random) -> tuple[SimpleNamespace, SimpleNamespace]:
    """A loop and an agent runtime as far as ``_publish_evaluation`` looks at them."""
    names = [f"act{i}" for i in range(rng.randint(0, 4))]
    actions = {n: SimpleNamespace(name=n, kind=rng.choice(["nod", "live_mocap"]),
                                  state=rng.choice(list(ActionState))) for n in names}
    weights = {n: _weight(rng) for n in names}
    consumers = {}
    for i in range(rng.randint(0, 3)):
        c = SimpleNamespace(running=rng.random() < 0.7,
                            solved_ns=rng.choice([None, 0, rng.randint(1, 10**12)]))
        if rng.random() < 0.8:
            c.sample_time_ns = rng.choice([None, 0, rng.randint(1, 10**12), 5 * 10**11])
        consumers[f"c{i}"] = c
    agent = SimpleNamespace(
        name="alice", skeleton=SimpleNamespace(version=3), actions=actions,
        effective_weights=lambda: weights, frames=7,
        checked_posture=rng.choice([None, (7, _DOF, _JOINTS), (7, _DOF, None),
                                    (6, _DOF, _JOINTS), (7, "other", _JOINTS),
                                    (7, _DOF, "other")]),
        kinematics=SimpleNamespace(joint_positions=lambda: _JOINTS, global_=None))
    rt = SimpleNamespace(agent=agent, consumers=consumers, skeleton_version=3,
                         last_triggered=rng.choice([None, 0.9, 0.2]),
                         frame_interval=rng.choice([0.0, 0.015]), due=0.0,
                         action_states=(), calibrating=None)
    loop = SimpleNamespace(
        stats=LoopStats(), period=0.01, settings=SimpleNamespace(publish_joints=rng.random() < 0.5),
        bones={}, timecode=None, outputs=_Outputs(rng.random() < 0.3),
        publisher=_Recorder(), _status_dirty=False,
        _warm_up=False)  # (the warm-up's scheduling: tests/daemon/test_daemon_warm_up.py)
    return loop, rt


def test_what_follows_an_update_is_that_of_the_reference(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("time.monotonic", lambda: 1.0)
    rng = random.Random(64)
    posture = SimpleNamespace(dof=_DOF, gm="gm")
    for _ in range(CASES // 3):
        loop, rt = _fake_evaluation(rng)
        old_loop, old_rt = copy.deepcopy((loop, rt))
        for _ in range(4):  # states change or not between evaluations
            for a, old_a in zip(rt.agent.actions.values(), old_rt.agent.actions.values(),
                                strict=True):
                if rng.random() < 0.3:
                    a.state = old_a.state = rng.choice(list(ActionState))
            frame = SimpleNamespace(received_ns=rng.choice([0, rng.randint(1, 10**12)]),
                                    decoded_ns=rng.choice([0, None, rng.randint(1, 10**12)]))
            trigger = rng.choice([None, frame])  # the frozen copy took it in a wrapper
            t, blend_ns = rng.uniform(0.0, 2.0), rng.randint(1, 10**12)
            loop._status_dirty = old_loop._status_dirty = False
            DaemonLoop._publish_evaluation(loop, rt, t, trigger, posture, blend_ns)
            ref._publish_evaluation(old_loop, old_rt, t, trigger and _Trigger(trigger),
                                    posture, blend_ns)
            new_call, old_call = loop.publisher.calls[-1], old_loop.publisher.calls[-1]
            *new_call, checked = new_call
            assert tuple(new_call) == old_call
            # the agent's answer for this frame's very DOF and joints (or DOF alone)
            held = rt.agent.checked_posture
            joints = new_call[4]
            assert checked is (held is not None and held[0] == 7 and held[1] is _DOF
                               and (joints is None or held[2] is joints))
            for new_info, old_info in zip(new_call[5], old_call[5], strict=True):
                assert type(new_info.weight) is type(old_info.weight)
                assert type(new_info.state) is type(old_info.state)
            assert (loop._status_dirty, rt.action_states, rt.due, rt.frame_interval,
                    rt.last_triggered) == (old_loop._status_dirty, old_rt.action_states,
                                           old_rt.due, old_rt.frame_interval,
                                           old_rt.last_triggered)
            assert loop.stats == old_loop.stats
            assert loop.outputs.calls == old_loop.outputs.calls


class _Sequencer:
    def __init__(self, pending: bool, fails: bool, log: list) -> None:
        self.pending, self.fails, self.log = pending, fails, log

    def run_due(self, t: float) -> None:
        self.log.append(("run_due", t))
        if self.fails:
            raise RuntimeError("sequencer")


class _Agent:
    def __init__(self, time: float | None, fails: bool, log: list) -> None:
        self.time, self.fails, self.log = time, fails, log

    def update(self, t: float) -> str:
        self.log.append(("update", t))
        if self.fails:
            raise ValueError("update")
        return f"posture at {t}"


def _one_agent_loop(rng_state: tuple, through_iterate: bool) -> tuple[SimpleNamespace, list]:
    """A loop with one agent due (rate-driven or by a frame), recording what it does."""
    rng = random.Random()
    rng.setstate(rng_state)
    log: list = []
    sequencer = None
    if rng.random() < 0.6:
        sequencer = _Sequencer(rng.random() < 0.7, rng.random() < 0.3, log)
    agent = _Agent(rng.choice([None, 0.5, 1.0, 2.0, rng.uniform(0.0, 3.0)]),
                   rng.random() < 0.2, log)
    rt = SimpleNamespace(agent=agent, sequencer=sequencer, skeleton_pending=False,
                         due=rng.choice([0.5, 1.0, 5.0]))
    loop = SimpleNamespace(
        _streams={}, _rearm=[], agents={"alice": rt}, control=SimpleNamespace(pending=0),
        scene=SimpleNamespace(links={}), _control_key="control", _publisher_key="publisher",
        _timers=[], _status_due=math.inf, _status_dirty=False, _last_status=0.0,
        period=0.01, stats=LoopStats(), handover=SimpleNamespace(fd=-1))
    loop._agent_failed = lambda rt, exc: log.append(("failed", repr(exc)))
    loop._publish_evaluation = lambda rt, t, trigger, posture, blend_ns: log.append(
        ("publish", t, trigger, posture, blend_ns))
    loop._evaluate_batch = lambda batch: DaemonLoop._evaluate_batch(loop, batch)
    if through_iterate:
        loop._publish_status = lambda now: None  # (the dirtiness is compared, below)
        DaemonLoop.iterate(loop, 1.0, {})
    else:  # what iterate did with its one run
        runs = []
        if rt.due <= 1.0:
            runs.append((rt, 1.0, None))
            rt.due += loop.period
            if rt.due <= 1.0:
                rt.due = 1.0 + loop.period
        if runs:
            DaemonLoop._evaluate_all(loop, runs)
    log.append(("dirty", loop._status_dirty, rt.due))  # (iterate publishes at once)
    return loop, log


def test_one_due_agent_is_evaluated_as_evaluate_all_did(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """iterate's written-out evaluation of its one agent does what ``_evaluate_all`` does
    with one run (the sequencer, the agent's time, a failure of either, the publish)."""
    monkeypatch.setattr("time.monotonic", lambda: 1.0)
    monkeypatch.setattr("time.monotonic_ns", lambda: NOW_NS)
    rng = random.Random(21)
    for _ in range(CASES):
        rng.random()
        state = rng.getstate()
        _, new = _one_agent_loop(state, True)
        _, old = _one_agent_loop(state, False)
        assert new == old
