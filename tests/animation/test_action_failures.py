"""A failing action hands its DOF back without a jump; an action cannot drive DOF of
body parts it did not declare (conflicts are decided on the declared parts)."""

import numpy as np
import pytest

from mocapd.animation.action import ActionParameterError, ActionState, SpecialisedAction
from mocapd.animation.agent import Agent

DT = 1 / 120


class _Fails(SpecialisedAction):
    kind = "fails"

    def build_scope(self, skeleton):
        return {"HEAD"}, skeleton.body_parts["HEAD"], False

    def generate(self, t):
        if t > 0.5:
            raise RuntimeError("generator bug")
        self.scope.values[:] = 0.4


def test_a_failed_high_priority_action_releases_its_dof_smoothly(skeleton):
    agent = Agent("h", skeleton)
    agent.create_action("oscillate", "low", parts=["HEAD"], amplitude=0.0, offset=-0.3)
    agent.add_action(_Fails("high", skeleton))
    agent.start("low", duration=0.0)
    agent.start("high", duration=0.0, priority=1)
    head = skeleton.dof_index("head_flexion")
    values = [agent.update(k * DT).dof[head] for k in range(150)]
    assert values[50] == pytest.approx(0.4)          # the high action held the head
    assert values[-1] == pytest.approx(-0.3)         # the low one has it back
    steps = np.abs(np.diff(values))
    # the 0.7 rad hand-over is spread over the release (a cubic step, steepest 1.5x)
    frames = _Fails.ABORT_RELEASE_S * 120
    assert steps.max() < 1.5 * 0.7 / frames * 1.2
    assert agent.actions["high"].state == ActionState.STOPPED
    assert agent.faults["action_failed"] == 1


class _Liar(SpecialisedAction):
    kind = "liar"

    def build_scope(self, skeleton):
        return {"HEAD"}, skeleton.body_parts["L_U_ARM"], False

    def generate(self, t):
        self.scope.values[:] = 0.0


def test_driving_undeclared_parts_is_refused(skeleton):
    with pytest.raises(ActionParameterError, match="drives DOF of L_U_ARM but declares only HEAD"):
        _Liar("liar", skeleton)


class _Glitch(SpecialisedAction):
    kind = "glitch"

    def build_scope(self, skeleton):
        return {"HEAD"}, skeleton.body_parts["HEAD"], False

    def generate(self, t):
        self.scope.values[:] = np.nan if abs(t - 0.5) < 0.5 * DT else 0.4


def test_a_single_non_finite_frame_holds_the_last_values_without_a_spike(skeleton):
    agent = Agent("h", skeleton)
    agent.create_action("oscillate", "other", parts=["HEAD"], amplitude=0.0, offset=-0.3)
    agent.add_action(_Glitch("glitch", skeleton))
    agent.start("other", duration=0.0)
    agent.start("glitch", duration=0.0, priority=1)
    head = skeleton.dof_index("head_flexion")
    values = [agent.update(k * DT).dof[head] for k in range(120)]
    np.testing.assert_allclose(values[10:], 0.4)       # no spike at the bad frame
    assert agent.faults["non_finite_values"] == 1
