"""The agent's usual frame tests its posture for the encoder (``Agent.checked_posture``,
its kernel's sum of squares of the DOF and joints), the loop passes that answer for the
very arrays it publishes, and the encoder then skips its own test: the frames must be
those of the encoder testing every posture itself, over daemon-like runs of a real
agent whose action turns out NaN, infinities and values past float32 in a DOF, in a
joint (through a far location) and in the Global Motion; no published frame holds a
value that is not finite.
"""

from __future__ import annotations

import math
import random
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest

from mocapd.animation.action import SpecialisedAction
from mocapd.animation.agent import Agent
from mocapd.daemon.loop import DaemonLoop, LoopStats
from mocapd.models.humanoid import build_humanoid
from mocapd.protocol.posture_encoder import WIRE_FLOAT, PostureEncoder

_HUGE = (3e38, 3.5e38, 1e39, 1e155, 1e200, 1e308, -1e300)
_BAD = (math.nan, math.inf, -math.inf)


class _Damaged(SpecialisedAction):
    """The whole body and the location (as the live-mocap action), damaged at random
    calls: a DOF, the location's translation (so every joint) or a rotation entry."""

    kind = "damaged-checked"

    def __init__(self, name: str, skeleton, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        super().__init__(name, skeleton)

    def build_scope(self, skeleton):
        dof = np.concatenate(list(skeleton.body_parts.values()))
        return set(skeleton.body_parts), np.sort(dof), True

    def generate(self, t):
        rng = self.rng
        n = self.scope.size
        self.scope.values[:] = 0.3 * np.sin(t + 0.1 * np.arange(n))
        c, s = np.cos(0.4 * t), np.sin(0.4 * t)
        self.scope.gm[:] = [[c, 0, s, 0.1 * t], [0, 1, 0, 0], [-s, 0, c, 0.2], [0, 0, 0, 1]]
        roll = rng.uniform()
        if roll < 0.1:
            self.scope.values[int(rng.integers(n))] = rng.choice(_HUGE + _BAD)
        elif roll < 0.2:
            self.scope.gm[int(rng.integers(3)), 3] = rng.choice(_HUGE + _BAD + (1e37, 1e38))
        elif roll < 0.25:
            self.scope.gm[int(rng.integers(3)), int(rng.integers(3))] = rng.choice(
                _HUGE + _BAD)


class _Recorder:
    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def posture(self, *args) -> bool:
        self.calls.append(args)
        return True


def _fake_loop(agent: Agent, joints: bool) -> tuple[SimpleNamespace, SimpleNamespace]:
    rt = SimpleNamespace(agent=agent, consumers={}, skeleton_version=agent.skeleton.version,
                         last_triggered=None, frame_interval=0.0, due=0.0,
                         action_states=(), calibrating=None)
    loop = SimpleNamespace(
        stats=LoopStats(), period=1 / 64, settings=SimpleNamespace(publish_joints=joints),
        bones={}, timecode=None, outputs=SimpleNamespace(by_agent={}),
        publisher=_Recorder(), _status_dirty=False)
    return loop, rt


def _finite_frame(frame: bytes, prefix: bytes) -> bool:
    body = msgpack.unpackb(frame[len(prefix):], raw=False)
    values = []
    for key in ("dof", "gm_position", "gm_quaternion", "joints"):
        raw = body.get(key)
        if raw is not None:
            values.append(np.frombuffer(raw, WIRE_FLOAT) if isinstance(raw, bytes) else
                          np.asarray(raw, dtype=np.float64))
    return all(np.isfinite(v).all() for v in values)


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning",
                            "ignore:invalid value encountered:RuntimeWarning")
@pytest.mark.parametrize("joints", [True, False])
@pytest.mark.parametrize("seed", range(3))
def test_checked_postures_give_the_frames_of_the_encoder_s_own_test(joints, seed) -> None:
    human = build_humanoid()
    agent = Agent("alice", human)
    agent.add_action(_Damaged("live", human, seed))
    agent.start("live", duration=0.0)
    loop, rt = _fake_loop(agent, joints)
    told, own = PostureEncoder("alice"), PostureEncoder("alice")
    rng = random.Random(seed)
    checked_frames = published = 0
    n = 1500
    for i in range(n):
        t = i / 64
        posture = agent.update(t)
        DaemonLoop._publish_evaluation(loop, rt, t, None, posture, 10**12 + i)
        (_, version, dof, gm, joints_out, actions, stamps, _bones, _timecode,
         checked) = loop.publisher.calls[-1]
        stamps.publish_ns, stamps.publish_wall_ns = 2 * 10**12 + i, 3 * 10**18 + i
        if checked:
            checked_frames += 1
            # the answer holds for exactly these arrays: finite, within float32
            assert np.isfinite(dof).all() and (np.abs(dof) < 3.4e38).all(), i
            if joints_out is not None:
                assert np.isfinite(joints_out).all() and (np.abs(joints_out) < 3.4e38).all()
        seq = i + rng.choice([0, 0, 0, 200, 70000])
        frame = told.encode_live(seq, version, dof, gm, joints_out, actions, stamps, checked)
        assert frame == own.encode_live(seq, version, dof, gm, joints_out, actions, stamps), i
        if frame is not None:
            published += 1
            assert _finite_frame(frame, told.prefix), i
    assert (told.fast, told.general) == (own.fast, own.general)
    assert published > n // 2
    if agent._sole_kernel is not None:  # JIT on: most frames are the kernel's
        assert checked_frames > n // 2
    else:
        assert checked_frames == 0


def test_an_answer_is_for_its_frame_and_arrays_only() -> None:
    """A later frame, another DOF array or other joints: no answer (the encoder tests)."""
    human = build_humanoid()
    agent = Agent("alice", human)
    agent.add_action(_Damaged("live", human, 9))
    agent.start("live", duration=0.0)
    loop, rt = _fake_loop(agent, True)
    for i in range(40):
        posture = agent.update(i / 64)
    held = agent.checked_posture
    if agent._sole_kernel is None:
        assert held is None
        return
    assert held is not None and held[1] is posture.dof
    DaemonLoop._publish_evaluation(loop, rt, 1.0, None, posture, 10**12)
    stale = agent.update(41 / 64)
    held = agent.checked_posture  # this frame's, or an older frame's (told by its count)
    assert held[1] is stale.dof if held[0] == agent.frames else held[1] is not stale.dof
    # the older posture published after a newer frame: no answer for it
    DaemonLoop._publish_evaluation(loop, rt, 1.0, None, posture, 10**12)
    assert loop.publisher.calls[-1][-1] is False
    # a copy of this frame's DOF, or joints not the kernel's: no answer
    DaemonLoop._publish_evaluation(loop, rt, 1.0, None,
                                   SimpleNamespace(dof=stale.dof.copy(), gm=stale.gm), 10**12)
    assert loop.publisher.calls[-1][-1] is False
