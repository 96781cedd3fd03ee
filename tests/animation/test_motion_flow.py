"""The simulated motion-flow root (paper 4.2, Algorithm 1, Tables 3 and 4)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from support.section4 import DT, Swing, hanging

from mocapd.animation.action import ActionParameterError
from mocapd.animation.agent import Agent
from mocapd.animation.kinematics import forward_kinematics
from mocapd.animation.motion_flow import MotionFlow


def test_a_hand_root_stays_on_the_bar_while_the_default_root_lets_it_wander(skeleton):
    hand = skeleton.resolve_node("r_hand")
    free = hanging(skeleton, None)
    rooted = hanging(skeleton, "r_hand")
    free_path = np.array([g[hand, :3, 3] for g in free])
    rooted_path = np.array([g[hand, :3, 3] for g in rooted])
    wander = np.linalg.norm(free_path - free_path[0], axis=1).max()
    held = np.linalg.norm(rooted_path - rooted_path[0], axis=1).max()
    assert wander > 0.2           # tens of centimetres with the default root
    assert held < 1e-3            # within a millimetre of the bar with the hand root
    # the posture is the same: only the global placement differs (Table 3)
    pelvis = skeleton.resolve_node("pelvis")
    np.testing.assert_allclose(
        np.linalg.norm(free[-1][hand, :3, 3] - free[-1][pelvis, :3, 3]),
        np.linalg.norm(rooted[-1][hand, :3, 3] - rooted[-1][pelvis, :3, 3]), atol=1e-9)


def test_an_internal_root_keeps_every_bone_and_moves_the_body(skeleton):
    """Table 4d: the right shoulder twist as root; the skeleton stays connected."""
    twist = skeleton.resolve_node("r_arm_twist")
    pelvis = skeleton.resolve_node("pelvis")
    rooted = hanging(skeleton, "r_arm_twist")
    rest = forward_kinematics(skeleton, skeleton.rest_dof, skeleton.rest_gm)
    parents = np.asarray(skeleton.parents)
    child = np.nonzero(parents >= 0)[0]

    def bones(g):
        return np.linalg.norm(g[child, :3, 3] - g[parents[child], :3, 3], axis=1)

    for g in rooted[::20]:
        np.testing.assert_allclose(bones(g), bones(rest), atol=1e-9)
    path = np.array([g[twist, :3, 3] for g in rooted])
    assert np.linalg.norm(path - path[0], axis=1).max() < 1e-9
    body = np.array([g[pelvis, :3, 3] for g in rooted])
    assert np.linalg.norm(body - body[0], axis=1).max() > 0.1


def test_the_most_recent_root_wins_and_the_switch_does_not_jump(skeleton):
    agent = Agent("h", skeleton)
    agent.create_action("oscillate", "arms", dofs=["r_shoulder_flexion", "l_shoulder_flexion"],
                        amplitude=0.5, offset=1.0, frequency=0.7)
    agent.add_action(Swing("swing", skeleton))
    agent.create_action("nod", "nod", count=0)
    agent.start("arms", duration=0.0, t=0.0, root="l_hand")
    agent.start("swing", duration=0.0, t=0.0)
    left, right = skeleton.resolve_node("l_hand"), skeleton.resolve_node("r_hand")
    frames = []
    for k in range(round(3.0 / DT) + 1):
        t = k * DT
        if k == round(1.5 / DT):
            agent.start("nod", duration=0.2, t=t, root="r_hand")  # later: it decides
        posture = agent.update(t)
        frames.append(forward_kinematics(skeleton, posture.dof, posture.gm))
    flow = next(c for c in agent.corrections if isinstance(c, MotionFlow))
    assert flow.describe()["root"] == skeleton.node_names[right]
    first = np.array([g[left, :3, 3] for g in frames[: round(1.5 / DT)]])
    second = np.array([g[right, :3, 3] for g in frames[round(1.5 / DT):]])
    assert np.ptp(first, axis=0).max() < 1e-9 and np.ptp(second, axis=0).max() < 1e-9
    # abrupt switch of which node is still, but no node jumps at the switch
    steps = np.array([np.linalg.norm(b[:, :3, 3] - a[:, :3, 3], axis=1).max()
                      for a, b in itertools.pairwise(frames)])
    k = round(1.5 / DT)
    assert steps[k - 1] < 3 * np.median(steps)


def test_without_a_root_the_body_stays_where_the_last_root_left_it(skeleton):
    agent = Agent("h", skeleton)
    agent.add_action(Swing("swing", skeleton))
    agent.create_action("oscillate", "arms", dofs=["r_shoulder_flexion"], amplitude=0.4,
                        offset=1.0)
    agent.start("swing", duration=0.0, t=0.0)
    agent.start("arms", duration=0.0, t=0.0, root="r_hand")
    for k in range(61):
        agent.update(k * DT)
    before = agent.posture.gm.copy()
    agent.stop("arms", duration=0.0, t=61 * DT)
    agent.update(61 * DT)
    # the correction in use stays: no snap back to the uncorrected location
    assert np.linalg.norm(agent.posture.gm[:3, 3] - before[:3, 3]) < 0.05


def test_a_root_must_name_a_node(skeleton):
    agent = Agent("h", skeleton)
    agent.create_action("oscillate", "arms", dofs=["r_shoulder_flexion"])
    with pytest.raises(ActionParameterError, match=r"root: .*no joint, segment or node 'tail'"):
        agent.start("arms", root="tail")
    with pytest.raises(ValueError, match="unknown lock"):
        MotionFlow(skeleton, lock="glue")


def test_a_faded_switch_moves_the_correction_over_the_fade(skeleton):
    agent = Agent("h", skeleton)
    agent.corrections.append(MotionFlow(skeleton, fade=0.5))
    agent.add_action(Swing("swing", skeleton))
    agent.create_action("nod", "nod", count=0)
    agent.start("swing", duration=0.0, t=0.0, root="l_hand")
    right = skeleton.resolve_node("r_hand")
    paths = []
    for k in range(round(2.0 / DT) + 1):
        t = k * DT
        if k == round(1.0 / DT):
            agent.start("nod", duration=0.2, t=t, root="r_hand")
        posture = agent.update(t)
        paths.append(forward_kinematics(skeleton, posture.dof, posture.gm)[right, :3, 3])
    paths = np.array(paths)
    during = paths[round(1.0 / DT): round(1.5 / DT)]
    after = paths[round(1.5 / DT) + 1:]
    assert np.ptp(during, axis=0).max() > 1e-3     # still moving while the fade runs
    assert np.ptp(after, axis=0).max() < 1e-9      # then held
