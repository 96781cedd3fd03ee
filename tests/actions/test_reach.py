"""The reach action: two-bone arm IK to a world target, limits, the clavicle's help,
hand orientation and the grasp around a cylinder, checked by forward kinematics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mocapd.actions.reach import FINGERS, ReachAction
from mocapd.animation.action import ActionParameterError, PostureView
from mocapd.animation.agent import Agent
from mocapd.animation.kinematics import forward_kinematics
from mocapd.models.objects import load_object
from mocapd.rotations import axis_angle_to_matrix, matrix_to_quat, matrix_to_rotvec


class Body:
    """A posture the reach sees (rest, or bent and placed), and FK of its result."""

    def __init__(self, skeleton, bend=False):
        rest = skeleton.rest_posture()
        self.skeleton = skeleton
        self.dof = np.array(rest.dof, dtype=float)
        self.gm = np.array(rest.gm, dtype=float)
        if bend:  # a body turned, moved and bent at the spine
            self.gm[:3, :3] = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), 0.7)
            self.gm[:3, 3] = [1.0, 0.9, -2.0]
            for name, value in (("lumbar_lower_flexion", 0.3), ("thoracic_lower_rotation", 0.2),
                                ("lumbar_upper_lateral_bend", 0.1)):
                self.dof[skeleton.dof_index(name)] = value

    def reach(self, **params):
        action = ReachAction("reach", self.skeleton, **params)
        action.bind(PostureView(self.dof, self.gm))
        action.start(duration=0.0)
        return action

    def solved(self, action, t=0.0):
        """World transforms of the posture with the reach's values after a frame at t."""
        action.execute(t)
        dof = self.dof.copy()
        dof[action.scope.dof] = action.scope.values
        return forward_kinematics(self.skeleton, dof, self.gm), dof


def node(skeleton, joint):
    """The first node of a joint (where its origin is)."""
    return int(skeleton.dof_node[skeleton.joint(joint).dofs[0]])


def random_arm(skeleton, rng, side, wrist=False):
    """A posture with the arm somewhere in front and to the side (within limits)."""
    dof = np.array(skeleton.rest_dof, dtype=float)
    shoulder = skeleton.joint(f"{side}_shoulder").dofs
    dof[shoulder[0]] = rng.uniform(-0.5, 2.0)   # flexion
    dof[shoulder[1]] = rng.uniform(0.0, 1.5)    # abduction
    dof[shoulder[2]] = rng.uniform(-0.5, 0.8)   # medial rotation
    dof[skeleton.dof_index(f"{side}_elbow_flexion")] = rng.uniform(0.3, 2.2)
    if wrist:
        dof[skeleton.dof_index(f"{side}_elbow_pronation")] = rng.uniform(-1.0, 1.0)
        dof[skeleton.dof_index(f"{side}_wrist_flexion")] = rng.uniform(-0.8, 0.8)
        dof[skeleton.dof_index(f"{side}_wrist_radial_deviation")] = rng.uniform(-0.4, 0.2)
    return dof


@pytest.mark.parametrize("side", ["left", "right"])
@pytest.mark.parametrize("bend", [False, True])
def test_the_wrist_reaches_random_reachable_targets_within_a_millimetre(skeleton, side, bend):
    s = side[0]
    body = Body(skeleton, bend)
    action = body.reach(side=side)
    wrist = node(skeleton, f"{s}_wrist")
    rng = np.random.default_rng(7)
    errors = []
    for k in range(100):
        arm = random_arm(skeleton, rng, s)
        dof = body.dof.copy()
        arm_dof = np.concatenate([skeleton.joint(f"{s}_{j}").dofs for j in ("shoulder", "elbow")])
        dof[arm_dof] = arm[arm_dof]
        target = forward_kinematics(skeleton, dof, body.gm)[wrist][:3, 3]
        action.set_params(target=target.tolist())
        g, _ = body.solved(action, t=0.01 * k)
        state = action.describe_state()
        assert state["reachable"] and not state["limited"]
        errors.append(float(np.linalg.norm(g[wrist][:3, 3] - target)))
        limits = skeleton.dof_limits[action.scope.dof]
        values = action.scope.values
        assert np.all(values >= limits[:, 0] - 1e-12) and np.all(values <= limits[:, 1] + 1e-12)
    assert max(errors) < 1e-3
    assert max(errors) < 1e-9  # analytic: exact to rounding


def test_a_target_out_of_reach_gets_the_arm_straight_and_pointing_at_it(skeleton):
    body = Body(skeleton, bend=True)
    action = body.reach(side="left", clavicle_share=0.5)
    rest_g = forward_kinematics(skeleton, body.dof, body.gm)
    shoulder_node, wrist = node(skeleton, "l_shoulder"), node(skeleton, "l_wrist")
    direction = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
    for distance in (1.0, 2.0, 5.0):
        target = rest_g[shoulder_node][:3, 3] + direction * distance
        action.set_params(target=target.tolist())
        g, dof = body.solved(action)
        shoulder = g[shoulder_node][:3, 3]
        arm = g[wrist][:3, 3] - shoulder
        aim = target - shoulder
        assert np.linalg.norm(arm) == pytest.approx(action.limb.reach, abs=1e-9)  # straight
        assert dof[skeleton.dof_index("l_elbow_flexion")] == 0.0
        cos = arm @ aim / np.linalg.norm(arm) / np.linalg.norm(aim)
        assert cos == pytest.approx(1.0, abs=1e-12)  # pointing at the target
        state = action.describe_state()
        assert not state["reachable"]
        assert state["error"] == pytest.approx(np.linalg.norm(target - g[wrist][:3, 3]),
                                               abs=1e-9)


def test_the_clavicle_extends_the_reach_beyond_the_arm(skeleton):
    body = Body(skeleton)
    rest_g = forward_kinematics(skeleton, body.dof, body.gm)
    shoulder = rest_g[node(skeleton, "l_shoulder")][:3, 3]
    wrist = node(skeleton, "l_wrist")
    forward = np.array([0.2, 0.1, 1.0]) / np.linalg.norm([0.2, 0.1, 1.0])
    without = body.reach(side="left", clavicle_share=0.0)
    helped = body.reach(side="left", clavicle_share=0.6)
    target = shoulder + forward * (without.limb.reach + 0.06)  # 6 cm beyond the arm
    for action in (without, helped):
        action.set_params(target=target.tolist())
    g_without, dof_without = body.solved(without)
    g_helped, dof_helped = body.solved(helped)
    assert not without.describe_state()["reachable"]
    assert np.linalg.norm(g_without[wrist][:3, 3] - target) == pytest.approx(0.06, abs=1e-3)
    assert helped.describe_state()["reachable"]
    assert np.linalg.norm(g_helped[wrist][:3, 3] - target) < 1e-9
    clavicle = skeleton.joint("l_clavicle").dofs
    assert np.all(dof_without[clavicle] == 0.0) and np.abs(dof_helped[clavicle]).max() > 0.1
    # within 90 % of the reach the clavicle stays at rest
    near = shoulder + forward * 0.8 * helped.limb.reach
    helped.set_params(target=near.tolist())
    _, dof_near = body.solved(helped)
    assert np.all(dof_near[clavicle] == 0.0)


@pytest.mark.parametrize("side", ["left", "right"])
def test_the_hand_takes_the_orientation_asked_for(skeleton, side):
    s = side[0]
    body = Body(skeleton)
    action = body.reach(side=side)
    wrist, hand = node(skeleton, f"{s}_wrist"), int(skeleton.joint(f"{s}_wrist").node)
    rng = np.random.default_rng(11)
    checked = 0
    for _ in range(60):
        g = forward_kinematics(skeleton, random_arm(skeleton, rng, s, wrist=True), body.gm)
        action.set_params(target=g[wrist][:3, 3].tolist(),
                          orientation=matrix_to_quat(g[hand][:3, :3]).tolist())
        solved, _ = body.solved(action)
        if action.describe_state()["limited"]:
            continue  # the IK's elbow swivel differs; the wrist's limits may not allow it
        checked += 1
        assert np.linalg.norm(solved[wrist][:3, 3] - g[wrist][:3, 3]) < 1e-9
        turn = solved[hand][:3, :3].T @ g[hand][:3, :3]
        assert np.linalg.norm(matrix_to_rotvec(turn)) < 1e-9
    assert checked > 40
    # without an orientation the hand stays in line with the forearm
    action.set_params(orientation=None)
    _, dof = body.solved(action)
    for name in ("elbow_pronation", "wrist_flexion", "wrist_radial_deviation"):
        assert dof[skeleton.dof_index(f"{s}_{name}")] == 0.0


@pytest.mark.parametrize("side", ["left", "right"])
@pytest.mark.parametrize("radius", [0.03, 0.04, 0.05])
def test_a_full_grasp_puts_the_fingertips_on_the_cylinder(skeleton, side, radius):
    s = side[0]
    body = Body(skeleton)
    action = body.reach(side=side, grasp=1.0, object=radius)
    g, _ = body.solved(action)
    to_hand = np.linalg.inv(g[int(skeleton.joint(f"{s}_wrist").node)])
    palm_side = 1.0 if s == "l" else -1.0  # the palm faces -x on the left, +x on the right
    for k, finger in enumerate(FINGERS):
        base = (to_hand @ g[node(skeleton, f"{s}_{finger}_cmc")])[:3, 3]
        cx, cy = action.object_centre(k)
        axis = np.array([-palm_side * cx, base[1] + cy])  # the cylinder's axis, along z
        points = [(to_hand @ g[node(skeleton, f"{s}_{finger}_{j}")])[:2, 3] for j in ("pip",
                                                                                      "dip")]
        tip = (to_hand @ g[skeleton.node_index(f"{s}_{finger}_tip")])[:2, 3]
        assert np.linalg.norm(tip - axis) == pytest.approx(radius, abs=1e-6), finger
        for p in points:  # the joints wrap on the surface, none inside
            assert np.linalg.norm(p - axis) >= radius - 1e-6
        # the cylinder sits against the palm (its surface at the palm's face)
        assert cx - radius == pytest.approx(0.01 * skeleton.extras["height"])


def test_grasp_closes_gradually_and_stops_at_the_object(skeleton):
    body = Body(skeleton)
    flex = [skeleton.dof_index(f"l_index_{j}_flexion") for j in ("mcp", "pip", "dip")]
    closures = []
    for grasp in (0.0, 0.5, 1.0):
        _, dof = body.solved(body.reach(grasp=grasp))
        closures.append(dof[flex])
    assert np.all(closures[0] == 0.0)
    np.testing.assert_allclose(closures[1], 0.5 * closures[2])
    np.testing.assert_allclose(np.degrees(closures[2]), [85.0, 100.0, 70.0])  # a fist
    _, around = body.solved(body.reach(grasp=1.0, object=0.04))
    assert np.all(around[flex] < closures[2]) and np.all(around[flex] > 0.0)
    action = body.reach(grasp=0.2, object=0.04)  # not closed enough to touch
    _, light = body.solved(action)
    np.testing.assert_allclose(light[flex], 0.2 * closures[2])
    action.modify(grasp=1.0)
    _, tight = body.solved(action)
    np.testing.assert_allclose(tight[flex], around[flex])


def test_scope_modes_and_errors(skeleton):
    left = ReachAction("r", skeleton, side="left")
    assert left.conflict_parts == {"L_U_ARM", "L_L_ARM", "L_FIST", "L_HAND"}
    assert not left.scope.drives_location
    assert ReachAction.describe()["modes"] == ["blended"]
    with pytest.raises(ActionParameterError, match="side"):
        ReachAction("r", skeleton, side="middle")
    with pytest.raises(ActionParameterError, match="fixed at creation"):
        left.set_params(side="right")
    with pytest.raises(ActionParameterError, match="quaternion"):
        left.set_params(orientation=[1.0, 0.0])
    with pytest.raises(ActionParameterError, match="non-zero"):
        left.set_params(orientation=[0.0, 0.0, 0.0, 0.0])
    left.set_params(orientation=[2.0, 0.0, 0.0, 0.0])
    assert left.params["orientation"] == (1.0, 0.0, 0.0, 0.0)  # normalised
    with pytest.raises(ActionParameterError, match="no humanoid arm"):
        ReachAction("r", load_object("box"))
    described = {p["name"]: p for p in ReachAction.describe()["params"]}
    assert described["orientation"]["type"] == "quat"
    assert described["orientation"]["default"] is None


def test_reach_beside_a_walk_without_arms_through_the_agent(skeleton):
    agent = Agent("h", skeleton)
    agent.create_action("walk", arms=False, speed=0.0)
    target = [0.25, 1.2, 0.4]
    agent.create_action("reach", target=target)
    agent.start("walk", duration=0.0)
    agent.start("reach", duration=0.0)  # no conflict: the walk leaves the arms
    for t in np.arange(0.0, 1.0, 1 / 60):
        posture = agent.update(t)
    g = forward_kinematics(skeleton, posture.dof, posture.gm)
    wrist = g[node(skeleton, "l_wrist")][:3, 3]
    # the reach solves on the posture it saw last frame; the standing walk barely moves
    assert math.dist(wrist, target) < 0.01


def test_joint_angles_recover_in_limit_angles_and_clamp_the_others(skeleton):
    from mocapd.actions._limb import JointAngles

    shoulder = JointAngles(skeleton, "r_shoulder")
    rng = np.random.default_rng(2)
    lo, hi = shoulder.limits[:, 0], shoulder.limits[:, 1]
    for _ in range(200):
        # the middle angle (abduction) beyond 90 degrees needs the second triple
        angles = rng.uniform(lo, hi)
        rows = shoulder.matrix(list(angles))
        found, clamped = shoulder.angles(rows)
        np.testing.assert_allclose(np.asarray(shoulder.matrix(found)), np.asarray(rows),
                                   atol=1e-12)
        assert not clamped
        assert np.all(np.asarray(found) >= lo - 1e-12) and np.all(np.asarray(found) <= hi + 1e-12)
    knee_like = JointAngles(skeleton, "l_ankle")
    out, clamped = knee_like.angles(knee_like.matrix([1.2, 0.0, 0.0]))  # beyond 25 degrees
    assert clamped and out[0] == pytest.approx(knee_like.limits[0, 1])


def test_joint_angles_agree_with_the_joint_decomposition(skeleton):
    from mocapd.actions._limb import JointAngles
    from mocapd.animation.joint_decomposition import compose_angles, decompose

    for joint in ("l_shoulder", "r_hip", "l_ankle", "r_clavicle"):
        split = JointAngles(skeleton, joint)
        rng = np.random.default_rng(4)
        angles = rng.uniform(-0.6, 0.6, size=(50, 3))
        rotations = compose_angles(angles, split.axes)
        reference = decompose(rotations, split.axes)
        for r, ref in zip(rotations, reference, strict=True):
            found, _ = split.angles(r)
            within = np.all((ref >= split.limits[:, 0]) & (ref <= split.limits[:, 1]))
            if within:
                np.testing.assert_allclose(found, ref, atol=1e-12)


def test_the_swivel_turns_the_elbow_about_the_shoulder_wrist_line(skeleton):
    body = Body(skeleton)
    rest_g = forward_kinematics(skeleton, body.dof, body.gm)
    shoulder_node, elbow_node, wrist = (node(skeleton, "l_shoulder"), node(skeleton, "l_elbow"),
                                        node(skeleton, "l_wrist"))
    target = rest_g[shoulder_node][:3, 3] + np.array([0.15, -0.1, 0.35])
    elbows = []
    for swivel in (0.0, 0.4):
        action = body.reach(target=target.tolist(), swivel=swivel)
        g, _ = body.solved(action)
        assert np.linalg.norm(g[wrist][:3, 3] - target) < 1e-9
        elbows.append(g[elbow_node][:3, 3])
    shoulder = rest_g[shoulder_node][:3, 3]
    line = (target - shoulder) / np.linalg.norm(target - shoulder)
    offsets = [(e - shoulder) - ((e - shoulder) @ line) * line for e in elbows]
    assert np.linalg.norm(offsets[0]) == pytest.approx(np.linalg.norm(offsets[1]))
    turn = math.atan2(np.cross(offsets[0], offsets[1]) @ line, offsets[0] @ offsets[1])
    assert turn == pytest.approx(0.4, abs=1e-9)


def test_the_grasp_takes_its_radius_from_an_object_agents_geometry(skeleton):
    bar = next(g for g in load_object("horizontal_bar").geometries if g.name == "bar")
    body = Body(skeleton)
    action = body.reach(side="right", grasp=1.0, object_geometry="horizontal_bar.bar")
    assert action.params["object"] == pytest.approx(float(bar.size[0]))
    g, _ = body.solved(action)
    to_hand = np.linalg.inv(g[int(skeleton.joint("r_wrist").node)])
    for k, finger in enumerate(FINGERS):  # no finger joint inside the bar
        base = (to_hand @ g[node(skeleton, f"r_{finger}_cmc")])[:3, 3]
        cx, cy = action.object_centre(k)
        axis = np.array([cx, base[1] + cy])
        for j in ("pip", "dip"):
            p = (to_hand @ g[node(skeleton, f"r_{finger}_{j}")])[:2, 3]
            assert np.linalg.norm(p - axis) >= bar.size[0] - 1e-6
    with pytest.raises(ActionParameterError, match="no round geometry 'frame'"):
        body.reach(object_geometry="box.frame")
    with pytest.raises(ActionParameterError, match=r"MODEL\.GEOMETRY"):
        body.reach(object_geometry="horizontal_bar")
