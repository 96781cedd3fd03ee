"""The agent's meta-controller: Table 2, fades, added mode, corrections, bad actions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mocapd.animation.action import (
    ActionParameterError,
    ActionState,
    ActionStateError,
    SpecialisedAction,
)
from mocapd.animation.agent import Agent, Correction
from mocapd.animation.weights import cubic_step

DT = 0.01
DOF = "l_shoulder_flexion"


def sinusoid(amplitude, frequency, phase, offset, tau):
    return offset + amplitude * math.sin(2 * math.pi * frequency * tau + phase)


def test_table2_two_sinusoids_on_one_dof(skeleton):
    """Table 2: B starts on A's DOF while A is active; Equation 1 at every frame."""
    agent = Agent("h", skeleton)
    a = agent.create_action("oscillate", "a", dofs=[DOF], amplitude=0.5, frequency=0.5,
                            offset=0.6)
    b = agent.create_action("oscillate", "b", dofs=[DOF], amplitude=0.3, frequency=1.5,
                            phase=1.0, offset=0.2)
    d = skeleton.dof_index(DOF)
    ta, tb, da, db = 0.0, 2.0, 0.5, 1.0  # start times and fade-in durations
    held = skeleton.rest_dof[d]  # what the remainder keeps while A fades in from nothing
    results, expected, sums = [], [], []
    for k in range(round(5.0 / DT) + 1):
        t = k * DT
        if k == 0:
            agent.start("a", weight=1.0, duration=da, priority=0)
        if math.isclose(t, tb):
            agent.start("b", weight=1.0, duration=db, priority=1)
        posture = agent.update(t)
        # The documented formula, computed independently of the library.
        r_a = cubic_step((t - ta) / da)
        r_b = cubic_step((t - tb) / db) if t >= tb else 0.0
        w_b = r_b
        w_a = (1.0 - w_b) * r_a
        theta_a = sinusoid(0.5, 0.5, 0.0, 0.6, t - ta)
        theta_b = sinusoid(0.3, 1.5, 1.0, 0.2, t - tb) if t >= tb else 0.0
        theta = (1.0 - w_a - w_b) * held + w_a * theta_a + w_b * theta_b
        results.append(posture.dof[d])
        expected.append(theta)
        assert a.scope.effective[0] == pytest.approx(w_a, abs=1e-12)
        assert b.scope.effective[0] == pytest.approx(w_b, abs=1e-12)
        sums.append(a.scope.effective[0] + b.scope.effective[0])
    results, expected, sums = map(np.array, (results, expected, sums))
    np.testing.assert_allclose(results, expected, atol=1e-12)
    times = np.arange(len(results)) * DT
    # once A is fully in, the weights sharing the DOF sum to 1 (B's fade-in included)
    np.testing.assert_allclose(sums[times >= da], 1.0, atol=1e-12)
    assert (sums[times < da] < 1.0).any()  # the fade-in from nothing
    # No jump. During B's takeover the step is bounded by the curves' slopes (1.6 + 2.9
    # rad/s) plus the weight change (1.5/s, cubic peak slope / duration) times their gap
    # (< 0.8 rad); during A's fade-in from rest, by A's slope + 3/s x 1.1 rad.
    steps = np.abs(np.diff(results))
    takeover = (times[1:] > tb) & (times[1:] <= tb + db)
    assert steps[takeover].max() < (1.6 + 2.9 + 1.5 * 0.8) * DT
    assert steps.max() < (1.6 + 3.0 * 1.1 + 2.9) * DT
    # B ends in full control, and the result is B's sinusoid
    assert results[-1] == pytest.approx(sinusoid(0.3, 1.5, 1.0, 0.2, times[-1] - tb))
    assert agent.effective_weights() == {"a": pytest.approx(0.0), "b": pytest.approx(1.0)}


def test_fade_in_from_nothing_and_out_to_nothing_keep_the_held_value(skeleton):
    agent = Agent("h", skeleton)
    agent.create_action("oscillate", "a", dofs=[DOF], amplitude=0.0, offset=1.0)
    d = skeleton.dof_index(DOF)
    agent.start("a", weight=1.0, duration=1.0)
    held = skeleton.rest_dof[d]
    for k in range(101):
        w = cubic_step(k * DT / 1.0)
        out = agent.update(k * DT).dof[d]
        # the remainder keeps the value the DOF had when the fade began
        assert out == pytest.approx((1 - w) * held + w * 1.0, abs=1e-12)
    assert out == pytest.approx(1.0)
    agent.stop("a", duration=0.5)
    t0 = 1.01
    for k in range(51):
        out = agent.update(t0 + k * DT).dof[d]
        assert out == pytest.approx(1.0, abs=1e-12)  # held 1.0, action 1.0
    assert agent.actions["a"].state == ActionState.STOPPED
    # after the fade-out to nothing the DOF keeps its last value
    assert agent.update(2.0).dof[d] == pytest.approx(1.0)
    assert agent.active_actions() == []


def test_a_lone_partial_weight_drives_its_dof_once_faded_in(skeleton):
    """A desired weight counts against the other actions on the DOF; alone, an action
    drives it fully (the weights on a DOF sum to 1), with no lag."""
    agent = Agent("h", skeleton)
    a = agent.create_action("oscillate", "a", dofs=[DOF], amplitude=0.0, offset=1.0)
    agent.start("a", weight=0.5, duration=0.0)
    d = skeleton.dof_index(DOF)
    values = [agent.update(k * DT).dof[d] for k in range(4)]
    np.testing.assert_allclose(values, 1.0)
    assert a.scope.effective[0] == pytest.approx(1.0)


def test_added_mode_layers_on_top_without_accumulating(skeleton):
    agent = Agent("h", skeleton)
    agent.create_action("oscillate", "base", dofs=["thoracic_lower_flexion"], amplitude=0.0,
                        offset=0.1)
    breath = agent.create_action("breathing", "breath", rate=0.5, depth=0.04)
    agent.start("base", duration=0.0)
    agent.update(0.0)
    agent.start("breath", duration=0.0)
    d = skeleton.dof_index("thoracic_lower_flexion")
    n = breath.scope.size
    for k in range(1, 301):
        t = k * DT
        out = agent.update(t).dof[d]
        tau = t - DT  # the breath's time origin is its first frame
        expected = 0.1 - 0.04 / n * 0.5 * (1 - math.cos(2 * math.pi * 0.5 * tau))
        assert out == pytest.approx(expected, abs=1e-12)
    agent.stop("breath", duration=0.0)
    assert agent.update(3.02).dof[d] == pytest.approx(0.1, abs=1e-12)


class _Lift(Correction):
    """Raises the agent by a fixed height (stands for the floor-contact correction)."""

    def __init__(self, dy):
        self.dy = dy
        self.calls = 0

    def apply(self, agent, posture):
        self.calls += 1
        out = posture.copy()
        out.gm[1, 3] += self.dy
        return out


def test_corrections_run_in_order_after_blending(skeleton):
    agent = Agent("h", skeleton)
    assert agent.corrections == []
    first, second = _Lift(0.1), _Lift(0.02)
    agent.corrections.extend([first, second])
    rest_y = skeleton.rest_gm[1, 3]
    for k in range(3):
        posture = agent.update(k * DT)
        # applied once per frame, never fed back into the blend
        assert posture.gm[1, 3] == pytest.approx(rest_y + 0.12)
    assert first.calls == second.calls == 3
    # forward kinematics got the corrected placement; actions see it too
    assert agent.kinematics.gm[1, 3] == pytest.approx(rest_y + 0.12)
    assert agent.view.gm[1, 3] == pytest.approx(rest_y + 0.12)


class _Failing(Correction):
    def __init__(self, how):
        self.how = how

    def apply(self, agent, posture):
        if self.how == "raise":
            raise RuntimeError("correction bug")
        out = posture.copy()
        out.gm[0, 3] = np.nan
        return out


def test_a_failing_correction_is_counted_and_skipped(skeleton):
    agent = Agent("h", skeleton)
    agent.corrections.extend([_Failing("raise"), _Lift(0.1), _Failing("nan")])
    posture = agent.update(0.0)
    assert posture.gm[1, 3] == pytest.approx(skeleton.rest_gm[1, 3] + 0.1)
    assert np.isfinite(posture.gm).all()
    assert agent.faults["correction_failed"] == 2


class _Broken(SpecialisedAction):
    kind = "broken"

    def build_scope(self, skeleton):
        return {"HEAD"}, skeleton.body_parts["HEAD"], False

    def generate(self, t):
        if 0.05 < t < 0.5:
            raise RuntimeError("generator bug")
        self.scope.values[:] = 0.2


class _NaN(SpecialisedAction):
    kind = "nan"

    def build_scope(self, skeleton):
        return {"NECK"}, skeleton.body_parts["NECK"], False

    def generate(self, t):
        self.scope.values[:] = np.nan if t > 0.05 else 0.1


def test_bad_actions_are_counted_and_never_corrupt_the_posture(skeleton):
    agent = Agent("h", skeleton)
    agent.add_action(_Broken("broken", skeleton))
    agent.add_action(_NaN("nan", skeleton))
    agent.start("broken", duration=0.0)
    agent.start("nan", duration=0.0)
    head = skeleton.body_parts["HEAD"]
    neck = skeleton.body_parts["NECK"]
    for k in range(10):
        posture = agent.update(k * DT)
        assert np.isfinite(posture.dof).all()
    np.testing.assert_allclose(posture.dof[head], 0.2)  # holds the last good value
    np.testing.assert_allclose(posture.dof[neck], 0.1)
    assert agent.faults["action_failed"] == 1
    assert agent.faults["non_finite_values"] == 4
    # the failed action fades out on its last good values, then stops
    assert agent.actions["broken"].state == ActionState.STOPPING
    assert agent.actions["nan"].running
    agent.update(0.5)
    assert agent.actions["broken"].state == ActionState.STOPPED
    # a failed action can be started again, and fades in from nothing
    agent.start("broken", duration=1.0)
    agent.update(1.0)
    assert agent.actions["broken"].scope.own[0] == 0.0
    agent.update(1.5)
    assert agent.actions["broken"].scope.own[0] == pytest.approx(0.5)


def test_actions_only_get_a_read_only_posture(skeleton):
    agent = Agent("h", skeleton)
    action = agent.create_action("nod")
    with pytest.raises(ValueError):
        action.posture.dof[0] = 1.0
    with pytest.raises(ValueError):
        action.posture.gm[0, 3] = 1.0
    agent.start("nod", duration=0.0)
    agent.update(0.0)
    posture = agent.update(0.1)
    np.testing.assert_array_equal(action.posture.dof, posture.dof)  # sees the new frame


def test_output_is_clipped_to_the_dof_limits(skeleton):
    agent = Agent("h", skeleton)
    agent.create_action("oscillate", "far", dofs=["head_flexion"], amplitude=0.0, offset=2.0)
    agent.start("far", duration=0.0)
    d = skeleton.dof_index("head_flexion")
    assert agent.update(0.0).dof[d] == pytest.approx(skeleton.dof_limits[d, 1])


def test_agent_lists_and_names_actions(skeleton):
    agent = Agent("h", skeleton)
    agent.create_action("nod")
    agent.create_action("nod")
    assert list(agent.actions) == ["nod", "nod-2"]
    with pytest.raises(ActionParameterError, match=r"no action .wave.*nod, nod-2"):
        agent.start("wave")
    with pytest.raises(ActionParameterError, match="no action"):
        agent.stop(["nod"])  # a malformed name from a client
    agent.start("nod")
    agent.update(0.0)
    assert agent.active_actions() == ["nod"]
    with pytest.raises(ActionStateError, match="stop it first"):
        agent.remove_action("nod")
    agent.remove_action("nod-2")
    summary = agent.describe()
    assert summary["actions"]["nod"]["state"] == "starting"
    assert summary["actions"]["nod"]["parts"] == ["HEAD"]


def test_time_going_back_or_nan_is_counted_and_ignored(skeleton):
    agent = Agent("h", skeleton)
    agent.create_action("oscillate", "a", dofs=[DOF], amplitude=0.3, frequency=1.0)
    agent.start("a", duration=0.0)
    d = skeleton.dof_index(DOF)
    agent.update(0.0)
    value = agent.update(0.1).dof[d]
    assert agent.update(0.05).dof[d] == pytest.approx(value)
    assert agent.update(float("nan")).dof[d] == pytest.approx(value)
    assert agent.faults["bad_time"] == 2
    assert agent.time == 0.1


def test_part_weights_show_a_partial_takeover(skeleton):
    agent = Agent("h", skeleton)
    agent.create_action("oscillate", "look", parts=["HEAD", "NECK"])
    agent.create_action("nod", "nod", count=0)
    agent.start("look", duration=0.0)
    agent.start("nod", duration=0.0, priority=1, weight=0.25)
    agent.update(0.0)
    assert agent.part_weights("look") == {"HEAD": pytest.approx(1.0), "NECK": 1.0}
    assert agent.part_weights("nod") == {"HEAD": 0.25}
    head = skeleton.dof_index("head_flexion")
    slot = int(np.nonzero(agent.actions["look"].scope.dof == head)[0][0])
    assert agent.actions["look"].scope.effective[slot] == pytest.approx(0.75)
    assert agent.effective_weights() == {"look": 1.0, "nod": 0.25}
