"""The fall action: an object agent under gravity onto the floor, bounces optional."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mocapd.actions.fall import FallAction, lowest_point
from mocapd.animation.action import ActionParameterError, ActionState, PostureView
from mocapd.animation.agent import Agent
from mocapd.animation.kinematics import forward_kinematics
from mocapd.models.objects import load_object, object_from_dict
from mocapd.rotations import axis_angle_to_matrix


@pytest.fixture(scope="module")
def box():
    return load_object("box")


class Placed:
    """A fall action on an object placed at ``height`` (GM y), tilted about x.

    The action runs on its own (weight 1, no other action): its location contribution
    is the placement the object reaches, fed back as the posture it sees, as an agent
    holding only this action would.
    """

    def __init__(self, skeleton, height, tilt=0.0, **params):
        self.skeleton = skeleton
        self.dof = np.array(skeleton.rest_dof, dtype=float)
        self.gm = np.eye(4)
        self.gm[:3, :3] = axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), tilt)
        self.gm[1, 3] = height
        self.action = FallAction("fall", skeleton, **params)
        self.action.bind(PostureView(self.dof, self.gm))
        self.action.start(duration=0.0)

    def update(self, t):
        assert self.action.execute(t)
        self.gm[:] = self.action.scope.gm
        return self.gm

    def low(self):
        """The lowest geometry point of the object where the fall put it."""
        return lowest_point(self.skeleton, forward_kinematics(self.skeleton, self.dof, self.gm))

    def run(self, rate, until, start=0.0):
        """Update at ``rate`` Hz from ``start`` to ``until``: (times, GM heights)."""
        times = start + np.arange(round((until - start) * rate) + 1) / rate
        return times, np.asarray([self.update(t)[1, 3] for t in times])


def test_the_box_hits_the_floor_at_the_closed_form_time_and_rests_on_it(box):
    obj = Placed(box, 2.0)
    g = 9.81
    t_hit = math.sqrt(2 * 2.0 / g)  # the box's GM is at the centre of its bottom face
    obj.update(0.0)
    assert obj.low() == pytest.approx(2.0, abs=1e-12)
    obj.update(0.5 * t_hit)
    assert obj.low() == pytest.approx(2.0 - 0.5 * g * (0.5 * t_hit) ** 2, abs=1e-9)
    assert not obj.action.describe_state()["resting"]
    obj.update(t_hit - 1e-3)
    assert obj.low() > 0.0
    obj.update(t_hit)
    assert abs(obj.low()) <= 1e-6
    for t in (t_hit + 0.01, t_hit + 1.0, 10.0):
        obj.update(t)
        assert abs(obj.low()) <= 1e-6
    state = obj.action.describe_state()
    assert state["resting"] and state["bounces"] == 0
    assert state["rest_time"] == pytest.approx(t_hit)
    np.testing.assert_allclose(obj.gm[:3, :3], np.eye(3))  # falls, never turns
    np.testing.assert_allclose(obj.gm[[0, 2], 3], 0.0)


def test_a_tilted_box_and_a_balloon_land_on_their_lowest_geometry_point(box):
    for skeleton, height, tilt in ((box, 1.5, 0.6), (load_object("balloon"), 3.0, 0.3)):
        obj = Placed(skeleton, height, tilt, floor=0.25)
        obj.update(0.0)
        start_low = obj.low()
        assert start_low < height  # the tilted box's corner, the balloon's string grip
        t_hit = math.sqrt(2 * (start_low - 0.25) / 9.81)
        obj.update(t_hit)
        assert obj.low() == pytest.approx(0.25, abs=1e-6)
        obj.update(t_hit + 2.0)
        assert obj.low() == pytest.approx(0.25, abs=1e-6)
        np.testing.assert_allclose(  # orientation kept
            obj.gm[:3, :3], axis_angle_to_matrix(np.array([1.0, 0, 0]), tilt), atol=1e-12)


def test_bounces_follow_the_restitution_and_stop_below_the_minimal_speed(box):
    e, g, v_min = 0.5, 9.81, 0.3
    obj = Placed(box, 1.0, restitution=e, min_speed=v_min)
    v0 = math.sqrt(2 * g * 1.0)
    t = [math.sqrt(2.0 / g)]
    v = e * v0
    speeds = []
    while v >= v_min:
        speeds.append(v)
        t.append(t[-1] + 2 * v / g)
        v *= e
    assert len(speeds) == 3  # 2.21, 1.11, 0.55 m/s; the next (0.28) is not made
    obj.update(0.0)
    for k, vk in enumerate(speeds):
        obj.update(t[k] + vk / g)  # the apex of bounce k + 1: e^2k of the drop
        assert obj.low() == pytest.approx(vk * vk / (2 * g), abs=1e-9)
        obj.update(t[k + 1])
        assert abs(obj.low()) <= 1e-6
    assert obj.action.describe_state()["bounces"] == len(speeds)
    obj.update(t[-1] + 0.05)
    assert abs(obj.low()) <= 1e-6  # rests: no last small hop
    assert obj.action.resting and obj.action.rest_time == pytest.approx(t[-1])


def test_the_path_is_a_function_of_time_not_of_the_frame_rate(box):
    paths = {}
    for rate in (30, 60, 120):
        paths[rate] = Placed(box, 1.8, restitution=0.6).run(rate, 3.0)
    t30, h30 = paths[30]
    for rate in (60, 120):
        times, heights = paths[rate]
        np.testing.assert_allclose(times[:: rate // 30], t30)
        np.testing.assert_allclose(heights[:: rate // 30], h30, atol=1e-12)
    assert h30.min() >= -1e-9
    # and between the 30 Hz frames the faster samplings follow the closed form
    _, h120 = paths[120]
    t_hit = math.sqrt(2 * 1.8 / 9.81)
    k = np.arange(h120.size) / 120.0
    falling = k < t_hit
    np.testing.assert_allclose(h120[falling], 1.8 - 0.5 * 9.81 * k[falling] ** 2, atol=1e-12)


def test_a_gravity_change_while_falling_continues_from_where_it_is(box):
    obj = Placed(box, 3.0)
    obj.update(0.0)
    before = obj.update(0.4)[1, 3]
    speed = -9.81 * 0.4
    obj.action.modify(gravity=1.62)  # the Moon
    assert obj.update(0.4)[1, 3] == pytest.approx(before, abs=1e-12)  # no jump
    assert obj.update(0.5)[1, 3] == pytest.approx(
        before + speed * 0.1 - 0.5 * 1.62 * 0.01, abs=1e-9)  # same speed, new gravity
    obj.action.modify(floor=1.0)  # the floor rises under it: it lands on the new one
    obj.run(100, 3.0, start=0.51)
    assert obj.low() == pytest.approx(1.0, abs=1e-6)


def test_at_rest_stop_releases_the_location(box):
    obj = Placed(box, 0.5, at_rest="stop", release=0.2)
    obj.run(100, 0.35)  # lands at 0.319 s
    assert obj.action.state == ActionState.STOPPING
    for t in np.arange(0.36, 0.7, 0.01):
        obj.action.execute(t)
    assert obj.action.state == ActionState.STOPPED
    assert abs(obj.low()) <= 1e-6  # the last contribution was the rest placement


def test_a_fall_through_the_agent_lands_the_rest_box_on_a_lower_floor(box):
    agent = Agent("box", box)
    agent.create_action("fall", floor=-1.0)
    agent.start("fall", duration=0.0)
    for t in np.arange(0.0, 1.0, 1 / 60):
        posture = agent.update(t)
    g = forward_kinematics(box, posture.dof, posture.gm)
    assert lowest_point(box, g) == pytest.approx(-1.0, abs=1e-6)


def test_bad_setups_are_refused(box):
    with pytest.raises(ActionParameterError, match="restitution"):
        FallAction("f", box, restitution=1.0)
    with pytest.raises(ActionParameterError, match="gravity"):
        FallAction("f", box, gravity=0.0)
    bare = object_from_dict({"name": "point"})
    with pytest.raises(ActionParameterError, match="no geometry"):
        FallAction("f", bare)


def test_an_object_on_or_below_the_floor_stays_where_it_is(box):
    obj = Placed(box, 0.0, floor=0.1)
    _, heights = obj.run(50, 1.0)
    assert np.all(heights == 0.0)
    assert obj.action.resting
