"""Action life cycle, parameter validation and the shipped specialised actions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mocapd.actions.breathing import BreathingAction
from mocapd.actions.nod import NodAction
from mocapd.actions.oscillate import OscillateAction
from mocapd.actions.spin import SpinAction
from mocapd.animation.action import (
    ActionParameterError,
    ActionState,
    ActionStateError,
    SpecialisedAction,
)
from mocapd.animation.agent import Agent
from mocapd.rotations import axis_angle_to_matrix

DT = 0.01


def osc(skeleton, **params):
    return OscillateAction("osc", skeleton, **{"dofs": ["head_flexion"], **params})


# -- life cycle ---------------------------------------------------------------------------

def test_life_cycle_states(skeleton):
    a = osc(skeleton)
    assert a.state == ActionState.CREATED and not a.running
    assert a.execute(0.0) is False
    a.start(weight=0.8, duration=0.5)
    assert a.state == ActionState.STARTING
    assert a.execute(0.0) and a.activated_at == 0.0
    a.execute(0.25)
    assert a.state == ActionState.STARTING
    assert a.scope.own[0] == pytest.approx(0.4)
    a.execute(0.5)
    assert a.state == ActionState.ACTIVE
    np.testing.assert_allclose(a.scope.desired, 0.8)
    a.stop(duration=0.5)
    a.execute(0.6)
    assert a.state == ActionState.STOPPING
    assert a.execute(1.0) is True  # the stop took effect at 0.6: fading until 1.1
    assert a.execute(1.1) is False
    assert a.state == ActionState.STOPPED and a.activated_at is None
    a.start()  # a stopped action can run again
    a.execute(2.0)
    assert a.activated_at == 2.0


def test_start_during_stopping_cancels_the_stop_without_a_jump(skeleton):
    a = osc(skeleton)
    a.start(duration=0.0)
    a.execute(0.0)
    a.stop(duration=1.0)
    a.execute(0.0)
    a.execute(0.5)
    w = a.scope.own[0]
    a.start(duration=1.0, t=0.5)
    a.execute(0.5)
    assert a.scope.own[0] == pytest.approx(w)
    assert a.state == ActionState.STARTING and a.activated_at == 0.0  # same activation


@pytest.mark.parametrize(
    ("call", "error", "match"),
    [
        (lambda a: a.stop(), ActionStateError, "cannot stop before it starts"),
        (lambda a: a.start(weight=1.5), ActionParameterError, r"weight must be in \[0, 1\]"),
        (lambda a: a.start(weight=-0.1), ActionParameterError, "weight"),
        (lambda a: a.start(weight=float("nan")), ActionParameterError, "weight"),
        (lambda a: a.start(weight="x"), ActionParameterError, "weight"),
        (lambda a: a.start(duration=-1.0), ActionParameterError, "duration"),
        (lambda a: a.start(duration=float("inf")), ActionParameterError, "duration"),
        (lambda a: a.start(mode="mixed"), ActionParameterError, "unknown mode 'mixed'"),
        (lambda a: a.start(priority=1.5), ActionParameterError, "priority"),
        (lambda a: a.modify(weight=0.5), ActionStateError, "only change"),
        (lambda a: a.modify(duration=1.0), ActionParameterError, "without a weight"),
    ],
)
def test_invalid_calls_raise_clear_errors(skeleton, call, error, match):
    a = osc(skeleton)
    with pytest.raises(error, match=match):
        call(a)
    assert a.state == ActionState.CREATED


def test_double_start_and_double_stop_are_refused(skeleton):
    a = osc(skeleton)
    a.start()
    with pytest.raises(ActionStateError, match="already starting; use modify"):
        a.start()
    a.stop()
    with pytest.raises(ActionStateError, match="already stopping"):
        a.stop()


def test_modify_weight_moves_with_a_transition(skeleton):
    a = osc(skeleton)
    a.start(weight=1.0, duration=0.0)
    a.execute(0.0)
    a.modify(weight=0.2, duration=1.0, t=0.0)
    a.execute(0.5)
    assert a.scope.own[0] == pytest.approx(0.6)
    a.execute(1.0)
    assert a.scope.own[0] == pytest.approx(0.2) and a.state == ActionState.ACTIVE


# -- parameters ---------------------------------------------------------------------------

def test_parameters_are_validated_at_creation(skeleton):
    with pytest.raises(ActionParameterError, match=r"unknown parameter.*speed"):
        osc(skeleton, speed=1.0)
    with pytest.raises(ActionParameterError, match="'amplitude' must be <= "):
        osc(skeleton, amplitude=10.0)
    with pytest.raises(ActionParameterError, match="'frequency' must be a number"):
        osc(skeleton, frequency="fast")
    with pytest.raises(ActionParameterError, match="'frequency' must be finite"):
        osc(skeleton, frequency=float("nan"))
    with pytest.raises(ActionParameterError, match="unknown DOF 'tail'"):
        osc(skeleton, dofs=["tail"])
    with pytest.raises(ActionParameterError, match="unknown body part 'TAIL'"):
        OscillateAction("o", skeleton, parts=["TAIL"])
    with pytest.raises(ActionParameterError, match="at least one DOF"):
        OscillateAction("o", skeleton)
    with pytest.raises(ActionParameterError, match="'count' must be an integer"):
        NodAction("n", skeleton, count=1.5)
    with pytest.raises(ActionParameterError, match="'count' must be finite"):
        NodAction("n", skeleton, count=float("nan"))
    with pytest.raises(ActionParameterError, match="'count' must be finite"):
        NodAction("n", skeleton, count=float("inf"))
    with pytest.raises(ActionParameterError, match="'count' must be a number"):
        NodAction("n", skeleton, count=True)
    with pytest.raises(ActionParameterError, match="axis must not be zero"):
        SpinAction("s", skeleton, axis=[0, 0, 0])
    with pytest.raises(ActionParameterError, match="three numbers"):
        SpinAction("s", skeleton, axis=[0, 1])


def test_runtime_parameters_change_and_structural_ones_do_not(skeleton):
    a = osc(skeleton, parts="NECK")  # comma-separated names are accepted too
    assert set(a.parts) == {"HEAD", "NECK"}
    a.modify(amplitude=0.2, frequency=2.0)
    assert a.params["amplitude"] == 0.2 and a.params["frequency"] == 2.0
    with pytest.raises(ActionParameterError, match="fixed at creation"):
        a.modify(dofs=["head_rotation"])
    with pytest.raises(ActionParameterError, match="must be >= 0"):
        a.modify(amplitude=-1.0)
    assert a.params["amplitude"] == 0.2


def test_parameters_are_introspectable(skeleton):
    desc = OscillateAction.describe()
    assert desc["kind"] == "oscillate" and desc["modes"] == ["blended", "added"]
    by_name = {p["name"]: p for p in desc["params"]}
    assert by_name["frequency"] == {
        "name": "frequency", "type": "float", "default": 0.5, "runtime": True,
        "doc": "oscillations per second", "unit": "Hz", "min": 0.0, "max": 50.0,
    }
    assert by_name["dofs"]["runtime"] is False
    assert BreathingAction.describe()["default_mode"] == "added"
    assert SpinAction.describe()["modes"] == ["blended"]
    for cls in (OscillateAction, BreathingAction, NodAction, SpinAction):
        for spec in cls.PARAMS:  # every default is itself valid
            spec.validate(spec.default)


def test_spin_refuses_added_mode(skeleton):
    with pytest.raises(ActionParameterError, match="supports mode"):
        SpinAction("s", skeleton).start(mode="added")


# -- the shipped actions ------------------------------------------------------------------

def test_oscillate_frequency_change_keeps_the_curve_continuous(skeleton):
    a = osc(skeleton, amplitude=0.3, frequency=1.0)
    a.start(duration=0.0)
    values = []
    for k in range(200):
        if k == 77:
            a.modify(frequency=3.0)
        a.execute(k * DT)
        values.append(a.scope.values[0])
    assert np.abs(np.diff(values)).max() < 0.3 * 2 * math.pi * 3.0 * DT * 1.01


def test_nod_nods_count_times_then_stops_itself(skeleton):
    agent = Agent("h", skeleton)
    nod = agent.create_action("nod", amplitude=0.3, frequency=2.0, count=3, release=0.2)
    agent.start("nod", duration=0.0)
    d = skeleton.dof_index("head_flexion")
    values = [agent.update(k * DT).dof[d] for k in range(200)]
    values = np.array(values)
    peaks = np.nonzero((values[1:-1] > values[:-2]) & (values[1:-1] >= values[2:]))[0]
    assert len(peaks) == 3
    assert values.max() == pytest.approx(0.3, abs=1e-3)
    assert nod.state == ActionState.STOPPED
    assert values[-1] == pytest.approx(0.0, abs=1e-9)  # ended at rest


def test_breathing_scope_is_the_spine_flexion(skeleton):
    b = BreathingAction("b", skeleton)
    names = [skeleton.dof_names[i] for i in b.scope.dof]
    assert names and all(n.endswith("flexion") for n in names)
    assert b.parts == {"THORAX", "ABDOMEN"}
    b.start(duration=0.0)
    b.execute(0.0)
    b.execute(2.0)  # half a breath at 0.25 Hz: full inhale
    assert b.scope.values.sum() == pytest.approx(-0.04)


def test_spin_turns_about_the_world_axis_through_the_agent(skeleton):
    agent = Agent("h", skeleton)
    spin = agent.create_action("spin", speed=1.0)
    assert spin.scope.size == 0 and spin.conflict_parts == {"GM"}
    agent.start("spin", duration=0.0)
    start_gm = agent.posture.gm.copy()
    for k in range(101):
        posture = agent.update(k * DT)
    np.testing.assert_allclose(posture.gm[:3, 3], start_gm[:3, 3])  # turns in place
    expected = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), 1.0) @ start_gm[:3, :3]
    np.testing.assert_allclose(posture.gm[:3, :3], expected, atol=1e-9)


class HoldLocation(SpecialisedAction):
    """Contributes a fixed location (stands for a keyframe's absolute location)."""

    kind = "hold"

    def build_scope(self, skeleton):
        return set(), np.zeros(0, dtype=np.intp), True

    def on_activate(self, t):
        self.scope.gm[:] = self.posture.gm

    def generate(self, t):
        pass


def yaw_of(m):
    return math.atan2(m[0, 2], m[0, 0])


def test_partial_weight_spin_for_several_turns_has_no_jump(skeleton):
    agent = Agent("h", skeleton)
    agent.add_action(HoldLocation("hold", skeleton))
    spin = agent.create_action("spin", speed=3.0)
    agent.start("hold", duration=0.0)
    agent.start("spin", weight=0.7, duration=0.0, priority=1)  # 0.7 spin, 0.3 hold
    yaws = []
    for k in range(1000):
        posture = agent.update(k * DT)
        yaws.append(yaw_of(posture.gm))
    assert spin.angle > 8 * math.pi  # more than four turns of the contribution
    turned = np.unwrap(yaws)
    steps = np.diff(turned)
    assert steps.min() > 0.0  # always turning forward
    assert steps.max() <= 0.7 * 3.0 * DT * (1 + 1e-6)  # never a jump
    assert turned[-1] - turned[0] == pytest.approx(0.7 * spin.angle, rel=1e-6)
    assert agent.actions["hold"].scope.gm_effective == pytest.approx(0.3)
