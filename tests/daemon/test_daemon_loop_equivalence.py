"""The loop's methods rewritten for fewer calls per iteration and per evaluation give what
the frozen copies of ``reference_loop`` gave: the poll's timeout and the control credit,
the loop rate, and what follows an agent's update (the posture's stamps and actions, the
agent's schedule, the status dirtiness), over many random fake loops."""

from __future__ import annotations

import copy
import math
import os
import random
from collections import deque
from types import SimpleNamespace

import numpy as np
import pytest
import reference_loop as ref
import zmq

from mocapd.animation.action import ActionState
from mocapd.daemon.loop import DaemonLoop, LoopStats, SensorTrigger

CASES = 3000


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
    for fd in range(rng.choice([0, 1, 2])):
        left = rng.uniform(-0.5, 2.0)
        streams[fd] = SimpleNamespace(timeout_s=lambda now_ns, left=left: left)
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


def test_the_poll_timeout_and_the_control_credit_are_those_of_the_reference() -> None:
    rng = random.Random(12)
    for _ in range(CASES):
        fake = _fake_timing(rng)
        now = rng.choice([1.0, rng.uniform(0.5, 2.5)])
        old = _bind(copy.copy(fake), ref._control_wait)
        new = _bind(copy.copy(fake), DaemonLoop._control_wait)
        expected = ref._timeout_ms(old, now)
        assert DaemonLoop._timeout_ms(new, now) == expected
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


def _weight(rng: random.Random) -> object:
    return rng.choice([rng.uniform(-0.5, 1.5), 0.0, 1.0, -0.0, 0, 1, 2, math.nan,
                       np.float64(rng.uniform(0.0, 1.0)), np.float64(1.2)])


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
        effective_weights=lambda: weights,
        kinematics=SimpleNamespace(joint_positions=lambda: "joints", global_=None))
    rt = SimpleNamespace(agent=agent, consumers=consumers, skeleton_version=3,
                         last_triggered=rng.choice([None, 0.9, 0.2]),
                         frame_interval=rng.choice([0.0, 0.015]), due=0.0,
                         action_states=(), calibrating=None)
    loop = SimpleNamespace(
        stats=LoopStats(), period=0.01, settings=SimpleNamespace(publish_joints=rng.random() < 0.5),
        bones={}, timecode=None, outputs=SimpleNamespace(wants=lambda name: False),
        publisher=_Recorder(), _status_dirty=False)
    return loop, rt


def test_what_follows_an_update_is_that_of_the_reference(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("time.monotonic", lambda: 1.0)
    rng = random.Random(64)
    posture = SimpleNamespace(dof="dof", gm="gm")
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
            trigger = rng.choice([None, SensorTrigger(frame)])
            t, blend_ns = rng.uniform(0.0, 2.0), rng.randint(1, 10**12)
            loop._status_dirty = old_loop._status_dirty = False
            DaemonLoop._publish_evaluation(loop, rt, t, trigger, posture, blend_ns)
            ref._publish_evaluation(old_loop, old_rt, t, trigger, posture, blend_ns)
            new_call, old_call = loop.publisher.calls[-1], old_loop.publisher.calls[-1]
            assert new_call == old_call
            for new_info, old_info in zip(new_call[5], old_call[5], strict=True):
                assert type(new_info.weight) is type(old_info.weight)
                assert type(new_info.state) is type(old_info.state)
            assert (loop._status_dirty, rt.action_states, rt.due, rt.frame_interval,
                    rt.last_triggered) == (old_loop._status_dirty, old_rt.action_states,
                                           old_rt.due, old_rt.frame_interval,
                                           old_rt.last_triggered)
            assert loop.stats == old_loop.stats


def test_the_pollers_list_the_loop_polls_is_changed_in_place() -> None:
    """The loop polls ``zmq.Poller.sockets`` itself (``zmq_poll``, without the poller's
    wrapper), taken once: register, modify (0 included) and unregister must change that
    list, not replace it."""
    poller = zmq.Poller()
    items = poller.sockets
    r, w = os.pipe()
    try:
        poller.register(r, zmq.POLLIN)
        poller.modify(r, 0)
        poller.register(w, zmq.POLLOUT)
        poller.modify(r, zmq.POLLIN)
        poller.unregister(w)
        assert poller.sockets is items and items == [(r, zmq.POLLIN)]
        os.write(w, b"x")
        assert zmq.zmq_poll(items, 0) == poller.poll(0) == [(r, zmq.POLLIN)]
    finally:
        os.close(r)
        os.close(w)
