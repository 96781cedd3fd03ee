"""Body-part conflicts (paper 3.3): refusal, priority takeover, regain."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapd.animation.action import (
    ActionConflictError,
    ActionParameterError,
    ActionState,
    ActionStateError,
)
from mocapd.animation.agent import Agent
from mocapd.models.humanoid import build_humanoid

DT = 0.01
_SKELETON = build_humanoid()


@pytest.fixture(scope="module")
def skeleton():
    return _SKELETON


def make_agent(skeleton):
    agent = Agent("h", skeleton)
    agent.create_action("oscillate", "look", parts=["HEAD", "NECK"], amplitude=0.1, offset=0.05)
    agent.create_action("nod", "nod", count=0, amplitude=0.2)
    return agent


def test_default_start_on_held_parts_is_refused_naming_parts_and_holder(skeleton):
    agent = make_agent(skeleton)
    agent.start("look")
    agent.update(0.0)
    with pytest.raises(ActionConflictError) as err:
        agent.start("nod")
    assert err.value.parts == ["HEAD"]
    assert err.value.holders == {"look": ["HEAD"]}
    assert "HEAD" in str(err.value) and "'look'" in str(err.value)
    assert agent.actions["nod"].state == ActionState.CREATED
    assert agent.faults["start_refused"] == 1


def test_a_bad_request_is_reported_as_such_before_any_conflict(skeleton):
    agent = make_agent(skeleton)
    agent.start("look")
    with pytest.raises(ActionParameterError, match="unknown mode"):
        agent.start("nod", mode="sideways")
    with pytest.raises(ActionParameterError, match="weight"):
        agent.start("nod", weight=2.0)
    assert agent.faults["start_refused"] == 0


def test_equal_or_lower_priority_is_refused(skeleton):
    agent = make_agent(skeleton)
    agent.start("look", priority=2)
    with pytest.raises(ActionConflictError):
        agent.start("nod", priority=2)
    with pytest.raises(ActionConflictError):
        agent.start("nod", priority=1)


def test_takeover_and_regain_with_continuous_weights(skeleton):
    agent = make_agent(skeleton)
    look, nod = agent.actions["look"], agent.actions["nod"]
    head = skeleton.dof_index("head_flexion")
    head_slot = int(np.nonzero(look.scope.dof == head)[0][0])
    neck_slots = np.isin(look.scope.dof, skeleton.body_parts["NECK"])
    agent.start("look", duration=0.2)
    history = []
    for k in range(400):
        t = k * DT
        if k == 50:
            agent.start("nod", priority=1, duration=0.5)  # takes HEAD over
        if k == 200:
            agent.stop("nod", duration=0.5)  # look regains HEAD
        posture = agent.update(t)
        w_look, w_nod = look.scope.effective[head_slot], nod.scope.effective[0]
        history.append((t, w_look, w_nod, posture.dof[head]))
        if t >= 0.2:
            assert w_look + w_nod == pytest.approx(1.0, abs=1e-12)
            np.testing.assert_allclose(look.scope.effective[neck_slots], 1.0)  # not shared
    t, w_look, w_nod, head_value = map(np.array, zip(*history, strict=True))
    assert w_nod[(t > 1.05) & (t < 2.0)].min() == pytest.approx(1.0)  # nod holds HEAD
    assert w_look[(t > 1.05) & (t < 2.0)].max() == pytest.approx(0.0)
    assert w_look[-1] == pytest.approx(1.0) and w_nod[-1] == 0.0  # look regained it
    assert nod.state == ActionState.STOPPED and look.state == ActionState.ACTIVE
    # transitions, not switches: cubic steps of 0.5 s move at most 1.5/0.5 per second
    assert np.abs(np.diff(w_nod)).max() <= 3.0 * DT + 1e-9
    assert np.abs(np.diff(w_look[t[:] >= 0.2])).max() <= 3.0 * DT + 1e-9
    assert np.abs(np.diff(head_value)).max() < 0.05
    # after regaining, HEAD follows look's sinusoid again
    expected = 0.05 + 0.1 * np.sin(2 * np.pi * 0.5 * t[-1])
    assert head_value[-1] == pytest.approx(expected, abs=1e-9)


def test_a_stopping_action_releases_its_parts(skeleton):
    agent = make_agent(skeleton)
    agent.start("look", duration=0.0)
    agent.update(0.0)
    agent.stop("look", duration=0.5)
    agent.start("nod", duration=0.5)  # same priority: a cross-fade, not a conflict
    look, nod = agent.actions["look"], agent.actions["nod"]
    head_slot = int(np.nonzero(look.scope.dof == skeleton.dof_index("head_flexion"))[0][0])
    for k in range(1, 60):
        agent.update(k * DT)
        total = look.scope.effective[head_slot] + nod.scope.effective[0]
        assert total == pytest.approx(1.0, abs=1e-12)  # equal durations: sums to 1
    assert look.state == ActionState.STOPPED


def test_added_mode_actions_never_conflict(skeleton):
    agent = Agent("h", skeleton)
    agent.create_action("oscillate", "chest", parts=["THORAX"])
    agent.create_action("breathing", "breath")
    agent.create_action("nod", "nod_on_top")
    agent.create_action("nod", "nod_blended")
    agent.start("chest")
    agent.start("nod_blended")
    agent.start("breath")  # added on THORAX held by 'chest'
    agent.start("nod_on_top", mode="added")  # added on HEAD held by 'nod_blended'
    agent.update(0.0)
    assert set(agent.active_actions()) == {"chest", "breath", "nod_on_top", "nod_blended"}


def test_location_is_a_part_for_conflicts(skeleton):
    agent = Agent("h", skeleton)
    agent.create_action("spin", "spin_a")
    agent.create_action("spin", "spin_b")
    agent.start("spin_a")
    with pytest.raises(ActionConflictError, match="GM held by 'spin_a'"):
        agent.start("spin_b")
    agent.start("spin_b", priority=1)


COMMANDS = st.lists(
    st.tuples(
        st.sampled_from(["start", "stop", "modify"]),
        st.sampled_from(["look", "nod", "arm", "chest", "breath", "spin"]),
        st.floats(0.0, 1.0),  # weight
        st.sampled_from([0.0, 0.1, 0.4]),  # duration
        st.integers(0, 2),  # priority
        st.integers(1, 30),  # frames to run afterwards
    ),
    min_size=1,
    max_size=12,
)


@settings(max_examples=25, deadline=None)
@given(commands=COMMANDS)
def test_any_command_sequence_keeps_weights_and_postures_sound(commands):
    skeleton = _SKELETON
    agent = Agent("h", skeleton)
    agent.create_action("oscillate", "look", parts=["HEAD", "NECK"], amplitude=0.2)
    agent.create_action("nod", "nod", count=0)
    agent.create_action("oscillate", "arm", parts=["L_U_ARM"], amplitude=0.5, offset=0.5)
    agent.create_action("oscillate", "chest", parts=["THORAX", "NECK"], amplitude=0.1)
    agent.create_action("breathing", "breath")
    agent.create_action("spin", "spin", speed=2.0)
    t = 0.0
    for command, name, weight, duration, priority, frames in commands:
        try:
            if command == "start":
                agent.start(name, weight=weight, duration=duration, priority=priority)
            elif command == "stop":
                agent.stop(name, duration=duration)
            else:
                agent.modify(name, weight=weight, duration=duration)
        except (ActionConflictError, ActionStateError):
            pass  # refused requests leave everything as it was
        for _ in range(frames):
            t += DT
            posture = agent.update(t)
            assert np.isfinite(posture.dof).all() and np.isfinite(posture.gm).all()
            lo, hi = skeleton.dof_limits[:, 0], skeleton.dof_limits[:, 1]
            assert np.all((posture.dof >= lo) & (posture.dof <= hi))
            r = posture.gm[:3, :3]
            np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
            total = np.zeros(skeleton.n_dof)
            for action in agent.actions.values():
                if action.running and action.mode == "blended":
                    total[action.scope.dof] += action.scope.effective
                    eff = action.scope.effective
                    assert np.all((eff >= 0.0) & (eff <= 1.0 + 1e-12))
            assert total.max() <= 1.0 + 1e-12
    # whatever happened, everything can be stopped, and then the posture holds still
    for action in agent.actions.values():
        if action.state in (ActionState.STARTING, ActionState.ACTIVE):
            agent.stop(action.name, duration=0.1)
    for _ in range(45):  # longer than any fade-out of the sequence (0.4 s)
        t += DT
        agent.update(t)
    assert agent.active_actions() == []
    held = agent.posture.copy()
    agent.update(t + DT)
    np.testing.assert_allclose(agent.posture.dof, held.dof, atol=1e-12)
    np.testing.assert_allclose(agent.posture.gm, held.gm, atol=1e-12)
