"""``Agent.rehearse``: the last update run again, its result dropped, changes nothing a
later update gives (the daemon's ``warm_up`` runs it shortly before a device frame is due).

Two agents built alike get the same frames, starts, stops and modifies at the same times;
one of them rehearses after every update (once or three times). Every update's posture
(bytes), kinematics, effective weights, action states and fault counts must be those of
the one that does not, and so must what a rehearsal leaves until the next update; it
rehearses after every update that took the usual frame, and only then. Over a live
capture with a sensor lost and back, the actions the shipped rigs layer on it (breathing
and a nod added, a keyframe clip taking the arms, an oscillation), fades and a frame that
gives NaN. Runs long enough for the
agent's periodic GM renormalisation to fall on rehearsed frames.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_live_mocap import _action, _calibrate, _frame, _motion, _performer

from mocapd.animation.action import ADDED, SpecialisedAction
from mocapd.animation.agent import Agent
from mocapd.mocap.placement import load_profile


class _NaNAt(SpecialisedAction):
    """The head's flexion; NaN at the times listed (a function of the time alone)."""

    kind = "nan-at"
    rehearsable = True

    def __init__(self, name, skeleton, bad_times=()):
        self.bad_times = set(bad_times)
        super().__init__(name, skeleton)

    def build_scope(self, skeleton):
        return {"HEAD"}, skeleton.body_parts["HEAD"][:1], False

    def generate(self, t):
        self.scope.values[:] = np.nan if t in self.bad_times else 0.1 * np.sin(t)


def _agent(skeleton, perf, t, bad_times):
    agent = Agent("performer", skeleton)
    live = _action(agent, fade=0.2, carry=False)
    i0 = _calibrate(live, perf, t, skeleton)
    agent.create_action("breathing", "breath")
    agent.create_action("nod", "nod")
    agent.create_action("keyframe", "wave", clip="wave", loop=True)
    agent.create_action("oscillate", "sway", parts=["L_HAND"], amplitude=0.3)
    agent.add_action(_NaNAt("glitch", skeleton, bad_times))
    return agent, live, i0


def _state(agent):
    """What a later update and a client see but the posture's values."""
    return (agent.effective_weights(), {n: a.state for n, a in agent.actions.items()},
            agent.faults.snapshot(), agent.frames, agent.time)


def _posture(agent):
    p = agent.posture
    return p.dof.tobytes(), p.gm.tobytes(), agent.kinematics.joint_positions().tobytes()


@pytest.mark.parametrize("rehearsals", [1, 3])
def test_rehearsals_change_nothing_a_later_update_gives(skeleton, rehearsals):
    t, dof, gm = _motion(skeleton, seconds=3.0)
    segments = load_profile("default-12").segments
    lost = segments.index("l_forearm")
    perf, _ = _performer(skeleton, t, dof, gm, segments, dropouts=[(lost, 2.2, 2.8)])
    i0 = None
    agents = []
    for _ in range(2):
        bad = set(t[[200, 201, 260]].tolist())
        agent, live, i0 = _agent(skeleton, perf, t, bad)
        agents.append((agent, live))
    script = {  # frame -> what both agents get before that frame's update
        i0: lambda a: (a.start("live", duration=0.0),
                       a.start("breath", mode=ADDED, duration=0.3),
                       a.start("nod", mode=ADDED, duration=0.0)),
        i0 + 20: lambda a: a.start("glitch", mode=ADDED, duration=0.1),
        i0 + 40: lambda a: a.start("wave", priority=1, duration=0.4),
        i0 + 90: lambda a: a.start("sway", priority=2, duration=0.2),
        i0 + 130: lambda a: a.modify("nod", weight=0.5, duration=0.3),
        i0 + 160: lambda a: a.stop("wave", duration=0.5),
        i0 + 200: lambda a: a.stop("sway", duration=0.0),
    }
    (plain, plain_live), (rehearsing, rehearsing_live) = agents
    ran = usual = 0
    for i in range(i0, len(t)):
        frame = _frame("tracker", i, perf.sample(t[i]), t[i])
        for agent, live in agents:
            if i in script:
                script[i](agent)
            live.feed(frame)
            agent.update(t[i])
        assert _posture(rehearsing) == _posture(plain), f"frame {i}"
        assert _state(rehearsing) == _state(plain), f"frame {i}"
        usual += plain._sole_weight is not None and plain._sole_weight[0] == plain.frames
        for _ in range(rehearsals):
            ran += rehearsing.rehearse()
        assert _posture(rehearsing) == _posture(plain), f"frame {i}, rehearsed"
        assert _state(rehearsing) == _state(plain), f"frame {i}, rehearsed"
    assert ran == rehearsals * usual and usual > 100
    assert plain.frames > 2 * 64  # (the renormalisation every 64 frames fell in)
    faults = plain.faults.snapshot()
    assert faults.get("non_finite_values", 0) >= 2  # (counted once each, by both)
    assert plain_live.flags == rehearsing_live.flags


def test_only_agents_whose_frame_is_its_actions_time_and_input_rehearse(skeleton):
    """No update yet, an action not shown rehearsable among the agent's (a plugin's
    default), corrections, or a last update not of the usual frame: no rehearsal, and
    nothing changed."""
    t, dof, gm = _motion(skeleton, seconds=0.5)
    segments = load_profile("default-12").segments
    perf, _ = _performer(skeleton, t, dof, gm, segments)

    def calibrated():
        agent = Agent("a", skeleton)
        live = _action(agent)
        i = _calibrate(live, perf, t, skeleton)
        assert not agent.rehearse()  # (no update yet)
        agent.start("live", duration=0.0)
        return agent, live, i

    def frames(agent, live, i, n=5):
        for k in range(i, i + n):
            live.feed(_frame("tracker", k, perf.sample(t[k]), t[k]))
            agent.update(t[k])
        return i + n

    agent, live, i = calibrated()
    frames(agent, live, i)
    assert agent.rehearse()  # (the control case)

    class _Plugin(SpecialisedAction):
        kind = "plugin-eq"

        def build_scope(self, skeleton):
            return {"HEAD"}, skeleton.body_parts["HEAD"][:1], False

        def generate(self, t):
            self.scope.values[:] = 0.0

    agent, live, i = calibrated()
    agent.add_action(_Plugin("plugin", skeleton))
    frames(agent, live, i)
    assert not agent.rehearse()

    agent, live, i = calibrated()
    agent.create_action("keyframe", "wave", clip="wave", loop=True)
    agent.start("wave", priority=1, duration=1.0)  # (fading in over live: the general path)
    i = frames(agent, live, i)
    before = (agent.frames, agent.time, agent.posture.dof.tobytes())
    assert not agent.rehearse()
    assert (agent.frames, agent.time, agent.posture.dof.tobytes()) == before
    agent.stop("wave", duration=0.0)
    frames(agent, live, i)
    assert agent.rehearse()
    agent.corrections.append(object())  # (any correction: never rehearsed)
    assert not agent.rehearse()
