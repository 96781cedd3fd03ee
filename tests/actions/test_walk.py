"""The walk action: planted stance feet, the speed regulator, turning, frame-rate
independence, smooth runtime changes and the absolute location it produces."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mocapd.actions.walk import DUTY, WalkAction
from mocapd.animation.action import ActionParameterError, PostureView
from mocapd.animation.agent import Agent
from mocapd.animation.kinematics import forward_kinematics
from mocapd.models.humanoid import foot_contact_points
from mocapd.models.objects import load_object


class Walker:
    """A walk running on its own (weight 1): its location is fed back as the posture it
    sees, as an agent holding only this action would."""

    def __init__(self, skeleton, gm=None, **params):
        self.skeleton = skeleton
        rest = skeleton.rest_posture()
        self.dof = np.array(rest.dof, dtype=float)
        self.gm = np.array(rest.gm if gm is None else gm, dtype=float)
        self.walk = WalkAction("walk", skeleton, **params)
        self.walk.bind(PostureView(self.dof, self.gm))
        self.walk.start(duration=0.0)
        self.contacts = foot_contact_points(skeleton)

    def update(self, t):
        assert self.walk.execute(t)
        self.dof[self.walk.scope.dof] = self.walk.scope.values
        self.gm[:] = self.walk.scope.gm

    def feet(self):
        """World (heel, ball) points of the left and right foot: (2, 2, 3)."""
        g = forward_kinematics(self.skeleton, self.dof, self.gm)
        out = []
        for side in "lr":
            c = self.contacts[f"{side}_foot"]
            m = g[c["node"]]
            out.append([m[:3, :3] @ c["heel"] + m[:3, 3], m[:3, :3] @ c["toe"] + m[:3, 3]])
        return np.array(out)

    def run(self, rate, until, start=0.0):
        """Frames from ``start`` to ``until`` at ``rate`` Hz: times, values, GM, feet,
        stance flags."""
        times = start + np.arange(round((until - start) * rate) + 1) / rate
        values, gms, feet, stance = [], [], [], []
        for t in times:
            self.update(t)
            values.append(self.walk.scope.values.copy())
            gms.append(self.gm.copy())
            feet.append(self.feet())
            stance.append(self.walk.stance())
        return times, np.array(values), np.array(gms), np.array(feet), np.array(stance)


def test_stance_feet_stay_where_they_landed(skeleton):
    walker = Walker(skeleton)
    rate = 120
    times, _, _, feet, stance = walker.run(rate, 6.0)
    speed = 1.2
    planted = stance[1:] & stance[:-1]  # (frames, side)
    worst = {}
    for k, point in enumerate(("heel", "ball")):
        p = feet[:, :, k, :]
        on_floor = (p[1:, :, 1] < 1e-4) & (p[:-1, :, 1] < 1e-4) & planted
        ground_speed = np.linalg.norm(np.diff(p[:, :, [0, 2]], axis=0), axis=-1) * rate
        assert on_floor.sum() > 0.3 * planted.sum()
        worst[point] = ground_speed[on_floor].max()
    # a heel or ball on the floor does not slide: well under 1 % of the walking speed
    assert worst["heel"] < 1e-3 * speed and worst["ball"] < 1e-3 * speed, worst
    # over the whole stance, heel rise included (the heel rolls over the planted ball),
    # the heel moves slowly compared with the body
    heel = feet[:, :, 0, :]
    heel_speed = np.linalg.norm(np.diff(heel[:, :, [0, 2]], axis=0), axis=-1) * rate
    late = times[1:] > 2.0  # after the speed regulator's ramp
    in_stance = heel_speed[planted & late[:, None]]
    assert in_stance.mean() < 0.06 * speed and in_stance.max() < 0.25 * speed
    # every planted frame has the heel or the ball on the floor, and no point goes under
    heel_down = feet[:, :, 0, 1] < 1e-4
    ball_down = feet[:, :, 1, 1] < 1e-4
    assert np.all(heel_down[stance] | ball_down[stance])
    assert feet[..., 1].min() > -1e-6
    # the swing foot leaves the floor
    assert feet[:, :, 1, 1][~stance].max() > 0.03


def test_the_walk_goes_at_its_speed_from_where_the_agent_stands_and_faces(skeleton):
    start = np.eye(4)
    yaw = math.pi / 2  # facing +X
    start[:3, :3] = [[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0],
                     [-math.sin(yaw), 0, math.cos(yaw)]]
    start[:3, 3] = [1.0, 0.98, 2.0]
    walker = Walker(skeleton, gm=start, speed=1.0, acceleration=2.0)
    times, _, gms, _, _ = walker.run(60, 5.0)
    # the regulator: 0.5 s to reach 1 m/s, then 1 m/s; the path is along +X
    assert walker.walk.velocity == pytest.approx(1.0)
    distance = 0.5 * 2.0 * 0.5 ** 2 + 1.0 * 4.5
    sway = 0.02
    assert gms[-1][0, 3] == pytest.approx(1.0 + distance, abs=1e-9)
    assert abs(gms[-1][2, 3] - 2.0) <= sway + 1e-9
    np.testing.assert_allclose(gms[:, :3, :3], np.broadcast_to(start[:3, :3], (len(gms), 3, 3)),
                               atol=1e-12)
    heights = gms[times > 2.0, 1, 3]
    assert 0.85 < heights.min() < heights.max() < 0.98  # the pelvis bobs below standing
    assert heights.max() - heights.min() > 0.01


def test_turning_follows_the_turning_rate_on_a_circle(skeleton):
    walker = Walker(skeleton, speed=1.0, turning=0.5, acceleration=1.0)
    times, _, gms, _, _ = walker.run(60, 8.0)
    yaw = np.unwrap(np.arctan2(gms[:, 0, 2], gms[:, 2, 2]))
    np.testing.assert_allclose(yaw, 0.5 * times, atol=1e-12)  # heading follows the turn
    # after the ramp the walking frame runs on a circle of radius v / turning = 2 m,
    # centred to the left of the start (+X); the sway moves the pelvis about it
    later = times > 1.5
    x, z = gms[later, 0, 3], gms[later, 2, 3]
    fit = np.linalg.lstsq(np.column_stack([x, z, np.ones_like(x)]), x * x + z * z,
                          rcond=None)[0]
    cx, cz = fit[0] / 2, fit[1] / 2
    radius = math.sqrt(fit[2] + cx * cx + cz * cz)
    assert radius == pytest.approx(2.0, abs=0.01)
    assert np.abs(np.hypot(x - cx, z - cz) - radius).max() < 0.025
    assert cx > 1.5 and abs(cz) < 0.5


def test_the_walk_is_a_function_of_time_not_of_the_frame_rate(skeleton):
    runs = {}
    for rate in (30, 60, 120):
        walker = Walker(skeleton, turning=0.3)
        _, values, gms, _, _ = walker.run(rate, 2.5)
        # a change after the frame at 2.5 s (a frame of every rate) takes effect there
        walker.walk.set_params(speed=1.6, turning=-0.2, step_length=0.7)
        _, more_values, more_gms, _, _ = walker.run(rate, 5.0, start=2.5 + 1 / rate)
        runs[rate] = (np.concatenate([values, more_values]), np.concatenate([gms, more_gms]))
    values30, gms30 = runs[30]
    for rate in (60, 120):
        values, gms = runs[rate]
        np.testing.assert_allclose(values[:: rate // 30], values30, atol=1e-9)
        np.testing.assert_allclose(gms[:: rate // 30], gms30, atol=1e-9)


def test_runtime_changes_are_smooth(skeleton):
    rate = 240
    walker = Walker(skeleton)
    walker.run(rate, 2.5)
    before = walker.gm.copy()
    walker.walk.set_params(speed=1.6, turning=-0.4, step_length=0.7)
    walker.update(2.5)  # the same time: nothing moves
    np.testing.assert_allclose(walker.gm, before, atol=1e-12)
    _times, values, gms, feet, stance = walker.run(rate, 6.0, start=2.5 + 1 / rate)
    steps = np.linalg.norm(np.diff(gms[:, :3, 3], axis=0), axis=1)
    assert steps.max() * rate < 2.0  # no location jump: under 2 m/s at 240 Hz
    assert np.abs(np.diff(values, axis=0)).max() < 0.06  # no DOF jump (rad per 1/240 s)
    assert walker.walk.velocity == pytest.approx(1.6)
    yaw = np.unwrap(np.arctan2(gms[:, 0, 2], gms[:, 2, 2]))
    assert np.diff(yaw).max() < 0 and np.diff(yaw) * rate == pytest.approx(-0.4)
    heel = feet[:, :, 0, :]
    on_floor = (heel[1:, :, 1] < 1e-4) & (heel[:-1, :, 1] < 1e-4) & stance[1:] & stance[:-1]
    slip = np.linalg.norm(np.diff(heel[:, :, [0, 2]], axis=0), axis=-1)[on_floor] * rate
    assert slip.max() < 1e-3


def test_the_joints_stay_within_their_limits(skeleton):
    walker = Walker(skeleton, speed=1.4, step_length=0.65, turning=0.2)
    _, values, _, _, _ = walker.run(60, 5.0)
    limits = skeleton.dof_limits[walker.walk.scope.dof]
    assert np.all(values >= limits[:, 0] - 1e-12) and np.all(values <= limits[:, 1] + 1e-12)


def test_a_zero_speed_walk_stands_still(skeleton):
    walker = Walker(skeleton, speed=0.0)
    _times, _, gms, feet, _stance = walker.run(30, 4.0)
    np.testing.assert_allclose(gms[:, [0, 2], 3], 0.0, atol=1e-12)
    assert feet[..., 1].max() < 1e-9  # both feet flat on the floor
    assert walker.walk.velocity == 0.0


def test_the_regulator_slows_down_smoothly_and_steps_shorten(skeleton):
    walker = Walker(skeleton, speed=1.2, acceleration=1.0)
    walker.run(60, 3.0)
    walker.walk.set_params(speed=0.3)
    walker.update(3.0)
    walker.update(3.5)
    assert walker.walk.velocity == pytest.approx(1.2 - 0.5)
    walker.run(60, 6.0, start=3.5 + 1 / 60)
    assert walker.walk.velocity == pytest.approx(0.3)
    prints = walker.walk.footprints()
    # at 0.3 m/s the cadence stays at its minimum and a step is 0.3 m, not 0.6
    gap = math.hypot(prints[0][0] - prints[1][0], prints[0][1] - prints[1][1])
    assert gap < 0.35 + 0.2


def test_scope_parts_and_errors(skeleton):
    walk = WalkAction("w", skeleton)
    assert walk.conflict_parts == {"GM", "PELVIS", "L_THIGH", "R_THIGH", "L_LEG", "R_LEG",
                                   "L_FOOT", "R_FOOT", "L_U_ARM", "R_U_ARM", "L_L_ARM",
                                   "R_L_ARM"}
    legs_only = WalkAction("w", skeleton, arms=False)
    assert not {"L_U_ARM", "R_U_ARM"} & legs_only.conflict_parts
    with pytest.raises(ActionParameterError, match="fixed at creation"):
        legs_only.set_params(arms=True)
    with pytest.raises(ActionParameterError, match="speed"):
        WalkAction("w", skeleton, speed=-1.0)
    with pytest.raises(ActionParameterError, match="not a humanoid"):
        WalkAction("w", load_object("box"))
    assert 0.0 < DUTY < 1.0


def test_an_agent_walks_with_it(skeleton):
    agent = Agent("h", skeleton)
    agent.create_action("walk", speed=1.0, acceleration=1.0)
    agent.start("walk", duration=0.3)
    for t in np.arange(0.0, 4.0 + 1e-9, 1 / 60):
        posture = agent.update(t)
    assert posture.gm[2, 3] == pytest.approx(0.5 + 3.0, abs=0.05)  # forward, +Z
    assert agent.actions["walk"].describe_state()["velocity"] == pytest.approx(1.0)


@pytest.mark.parametrize("turning", [1.0, -1.0])
def test_turning_on_the_spot_pivots_on_the_balls_of_the_feet(skeleton, turning):
    rate = 120
    walker = Walker(skeleton, speed=0.0, turning=turning)
    _, values, gms, feet, stance = walker.run(rate, 5.0)
    np.testing.assert_allclose(gms[:, [0, 2], 3], 0.0, atol=1e-12)  # turns in place
    yaw = np.unwrap(np.arctan2(gms[:, 0, 2], gms[:, 2, 2]))
    assert yaw[-1] == pytest.approx(turning * 5.0)
    ball = feet[:, :, 1, :]
    planted = stance[1:] & stance[:-1] & (ball[1:, :, 1] < 1e-4) & (ball[:-1, :, 1] < 1e-4)
    slip = np.linalg.norm(np.diff(ball[:, :, [0, 2]], axis=0), axis=-1)[planted] * rate
    assert slip.max() < 1e-6
    limits = skeleton.dof_limits[walker.walk.scope.dof]
    hips = [list(walker.walk.scope.dof).index(skeleton.dof_index(f"{s}_hip_medial_rotation"))
            for s in "lr"]
    assert np.all(np.abs(values[:, hips]) < limits[hips, 1] - 1e-3)  # never at the limit
