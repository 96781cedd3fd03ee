"""Floor contact (paper 4.4): heel and toe sensors kept on the floor after blending."""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
import pytest
from support.section4 import Bob

from mocapd.animation.action import Param, SpecialisedAction
from mocapd.animation.agent import Agent
from mocapd.animation.floor_contact import FloorContact, FloorContactError
from mocapd.animation.kinematics import forward_kinematics
from mocapd.animation.skeleton import Posture, SkeletonBuilder
from mocapd.models.humanoid import foot_contact_points

TOL = 1e-4  # 0.1 mm
RATE = 60.0


class Follower(SpecialisedAction):
    """A state-dependent action: it records the location height it sees each frame."""

    kind: ClassVar[str] = "test-follower"
    PARAMS: ClassVar[tuple[Param, ...]] = (Param("dof", "str", "head_flexion", ""),)

    def __init__(self, name: str, skeleton: Any, **params: Any) -> None:
        super().__init__(name, skeleton, **params)
        self.seen: list[float] = []

    def build_scope(self, skeleton: Any) -> tuple[set[str], np.ndarray, bool]:
        return {"HEAD"}, np.array([skeleton.dof_index(self.params["dof"])]), False

    def generate(self, t: float) -> None:
        self.seen.append(float(self.posture.gm[1, 3]))
        self.scope.values[:] = 0.0


def sensor_world(skeleton, posture: Posture) -> np.ndarray:
    """World positions of every foot contact point, by the full forward kinematics."""
    g = forward_kinematics(skeleton, posture.dof, posture.gm)
    out = []
    for entry in foot_contact_points(skeleton).values():
        m = g[entry["node"]]
        for key, value in entry.items():
            if key != "node":
                out.append(m[:3, :3] @ value + m[:3, 3])
    return np.array(out)


def legs_agent(skeleton, mode: str, **floor: Any) -> tuple[Agent, FloorContact]:
    """The humanoid bobbing, with oscillating ankles and knees, and a floor correction."""
    agent = Agent("h", skeleton)
    agent.add_action(Bob("bob", skeleton))
    agent.create_action("oscillate", "ankles", dofs=["l_ankle_dorsiflexion",
                                                     "r_ankle_dorsiflexion"],
                        amplitude=0.35, frequency=0.7)
    agent.create_action("oscillate", "left_knee", dofs=["l_knee_flexion", "l_hip_flexion"],
                        amplitude=0.4, frequency=0.5, offset=0.45)
    floor_contact = FloorContact(skeleton, mode=mode, **floor)
    agent.corrections.append(floor_contact)
    for name in ("bob", "ankles", "left_knee"):
        agent.start(name, duration=0.3)
    return agent, floor_contact


def run(agent: Agent, seconds: float = 4.0) -> list[Posture]:
    return [agent.update(k / RATE).copy() for k in range(round(seconds * RATE) + 1)]


def heights(skeleton, postures, point=(0.0, 0.0, 0.0), normal=(0.0, 1.0, 0.0)):
    n = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
    return np.array([(sensor_world(skeleton, p) - point) @ n for p in postures])


def test_touch_mode_puts_the_lowest_sensor_on_the_floor_every_frame(skeleton):
    agent, floor = legs_agent(skeleton, "touch")
    postures = run(agent)
    h = heights(skeleton, postures)
    lowest = h.min(axis=1)
    assert np.all(lowest >= -TOL) and np.all(lowest <= TOL), (lowest.min(), lowest.max())
    # the correction's own report agrees with the independent forward kinematics
    np.testing.assert_allclose(floor.last_heights, h[-1], atol=1e-9)
    # the uncorrected motion floated and sank (otherwise this proves nothing)
    raw, _ = legs_agent(skeleton, "touch")
    raw.corrections.clear()
    raw_lowest = heights(skeleton, run(raw)).min(axis=1)
    assert raw_lowest.min() < -0.02 and raw_lowest.max() > 0.02
    # only the location moved: the DOF are the blend's
    np.testing.assert_array_equal(np.array([p.dof for p in postures]),
                                  np.array([p.dof for p in run(legs_agent(skeleton, "touch")[0])]))


def test_no_penetration_mode_only_lifts(skeleton):
    agent, _ = legs_agent(skeleton, "no_penetration")
    h = heights(skeleton, run(agent))
    lowest = h.min(axis=1)
    assert np.all(lowest >= -TOL), lowest.min()
    raw, _ = legs_agent(skeleton, "no_penetration")
    raw.corrections.clear()
    raw_lowest = heights(skeleton, run(raw)).min(axis=1)
    floating = raw_lowest > TOL
    sinking = raw_lowest < -TOL
    assert floating.any() and sinking.any()
    # a floating body is left where it is, a sinking one is lifted onto the floor
    np.testing.assert_allclose(lowest[floating], raw_lowest[floating], atol=1e-9)
    np.testing.assert_allclose(lowest[sinking], 0.0, atol=TOL)


def test_a_tilted_floor(skeleton):
    tilt = math.radians(12.0)
    normal = (0.0, math.cos(tilt), -math.sin(tilt))  # rises towards -z
    point = (0.3, 0.05, -0.2)
    agent, floor = legs_agent(skeleton, "touch", point=point, normal=normal)
    postures = run(agent, 3.0)
    lowest = heights(skeleton, postures, point, normal).min(axis=1)
    assert np.all(np.abs(lowest) <= TOL), (lowest.min(), lowest.max())
    # the translation is along the normal: the corrected body moved off the vertical
    raw, _ = legs_agent(skeleton, "touch", point=point, normal=normal)
    raw.corrections.clear()
    raw_last = run(raw, 3.0)[-1]
    moved = postures[-1].gm[:3, 3] - raw_last.gm[:3, 3]
    assert np.linalg.norm(np.cross(moved, floor.normal)) < 1e-9
    assert abs(moved @ floor.normal - floor.last_shift) < 1e-9


def test_static_offset_keeps_the_sensors_that_high(skeleton):
    agent, _ = legs_agent(skeleton, "touch", offset=0.012)
    lowest = heights(skeleton, run(agent, 2.0)).min(axis=1)
    np.testing.assert_allclose(lowest, 0.012, atol=TOL)


def test_state_dependent_action_sees_the_corrected_location_next_frame(skeleton):
    agent, _ = legs_agent(skeleton, "touch")
    follower = agent.add_action(Follower("follow", skeleton))
    agent.start("follow", duration=0.1)
    published = [p.gm[1, 3] for p in run(agent, 2.0)]
    seen = follower.seen
    # the follower runs from the first frame on and sees the previous frame's posture
    assert len(seen) == len(published)
    np.testing.assert_allclose(seen[1:], published[:-1], atol=0.0)
    # and that was the corrected location, not the blended one
    raw, _ = legs_agent(skeleton, "touch")
    raw.corrections.clear()
    raw_heights = [p.gm[1, 3] for p in run(raw, 2.0)]
    assert max(abs(a - b) for a, b in zip(seen[1:], raw_heights[:-1], strict=True)) > 0.01


def test_the_correction_does_not_accumulate(skeleton):
    """A still body sunk 3 cm is lifted by 3 cm every frame, not by 3 cm more each frame."""
    agent = Agent("h", skeleton)
    agent.add_action(Bob("bob", skeleton, amplitude=0.0))
    floor = FloorContact(skeleton)
    agent.corrections.append(floor)
    agent.start("bob", duration=0.0)
    shifts = []
    for k in range(20):
        agent.update(k / RATE)
        shifts.append(floor.last_shift)
    np.testing.assert_allclose(shifts, 0.0, atol=1e-12)  # at rest the feet are on the floor
    sunk = skeleton.rest_posture()
    sunk.gm[1, 3] -= 0.03
    assert floor.apply(agent, sunk).gm[1, 3] == pytest.approx(skeleton.rest_gm[1, 3], abs=1e-12)
    assert floor.apply(agent, sunk).gm[1, 3] == pytest.approx(skeleton.rest_gm[1, 3], abs=1e-12)


def test_a_skeleton_without_foot_contacts_is_refused_at_construction():
    b = SkeletonBuilder("stick", version=1)
    b.declare_body_parts(["BODY"])
    gm = b.add_gm("global_motion")
    b.add_joint("hinge", gm, [0, 0.5, 0], [("hinge_x", "+x", (-1.0, 1.0))], "BODY")
    b.add_segment("body", gm)
    stick = b.build()
    with pytest.raises(FloorContactError, match="no foot contact points"):
        FloorContact(stick)


def test_bad_options_are_refused(skeleton):
    with pytest.raises(FloorContactError, match="mode"):
        FloorContact(skeleton, mode="glue")
    with pytest.raises(FloorContactError, match="normal"):
        FloorContact(skeleton, normal=(0.0, 0.0, 0.0))
    with pytest.raises(FloorContactError, match="l_hand"):
        FloorContact(skeleton, segments=["l_hand"])
    only_left = FloorContact(skeleton, segments=["l_foot"])
    assert only_left.sensor_names == ("l_foot.heel", "l_foot.toe")


def test_a_foreign_agent_is_refused(skeleton):
    from mocapd.models.humanoid import build_humanoid

    other = build_humanoid(1.6)
    floor = FloorContact(other)
    agent = Agent("h", skeleton)
    agent.corrections.append(floor)
    agent.update(0.0)
    assert agent.faults.snapshot().get("correction_failed", 0) == 1


def test_sequential_walks_neither_float_nor_sink(humanoid):
    """Figure 14: two walks of different gait, the second taking over from the first,
    blended without knowing about each other's phase; with floor contact the lowest foot
    point stays on the floor on every frame."""
    from mocapd.animation.agent import Agent

    agent = Agent("h", humanoid)
    floor = FloorContact(humanoid)
    agent.corrections.append(floor)
    agent.create_action("walk", "slow", speed=0.8, step_length=0.5)
    agent.create_action("walk", "fast", speed=1.6, step_length=0.75)
    agent.start("slow", duration=0.0, t=0.0)
    lowest, shifts = [], []
    for k in range(round(4.0 * 120) + 1):
        t = k / 120
        if k == 2 * 120:
            agent.stop("slow", duration=0.6, t=t)
            agent.start("fast", duration=0.6, t=t)
        agent.update(t)
        lowest.append(float(np.min(floor.last_heights)))
        shifts.append(float(floor.last_shift))
    lowest = np.array(lowest)
    assert lowest.min() >= -1e-4 and lowest.max() <= 1e-4
    # the blend alone floats or sinks: the correction had something to do
    assert np.abs(shifts).max() > 1e-3
