"""Agent attachment (paper 4.3): carried agents follow their node in the same frame."""

from __future__ import annotations

import numpy as np
import pytest
from support.section4 import DT, Drift

from mocapd.animation.agent import Agent
from mocapd.animation.attachment import AttachmentError, Scene
from mocapd.models.objects import load_object


def _human(skeleton) -> Agent:
    human = Agent("human", skeleton)
    human.create_action("oscillate", "arm", dofs=["r_shoulder_flexion", "r_elbow_flexion"],
                        amplitude=0.6, offset=0.8, frequency=0.6)
    human.add_action(Drift("drift", skeleton))
    human.start("arm", duration=0.0, t=0.0)
    human.start("drift", duration=0.0, t=0.0)
    return human


def _object(name: str, kind: str, velocity=(0.0, 0.0, 0.0), start=(0.0, 1.0, 0.5)) -> Agent:
    skeleton = load_object(kind)
    agent = Agent(name, skeleton)
    agent.add_action(Drift("own", skeleton, velocity=velocity, start=start))
    agent.start("own", duration=0.0, t=0.0)
    return agent


def test_a_carried_agent_follows_its_node_in_the_same_frame(skeleton):
    human, box = _human(skeleton), _object("box", "box", velocity=(1.0, 0.0, 0.0))
    scene = Scene([box, human])  # added passive first: the order comes from the chain
    scene.update(0.0)
    hand = skeleton.resolve_node("r_hand")
    relative = np.linalg.inv(human.kinematics.global_[hand]) @ box.posture.gm
    scene.attach("human", "r_hand", "box")
    assert scene.order() == ["human", "box"]
    for k in range(1, 181):
        scene.update(k * DT)
        expected = human.kinematics.global_[hand] @ relative
        np.testing.assert_allclose(box.posture.gm, expected, atol=1e-12)  # no lag
    # the box's own location action is overridden, not its existence
    assert box.actions["own"].running


def test_a_chain_updates_in_order_and_a_cycle_is_refused(skeleton):
    human, box = _human(skeleton), _object("box", "box")
    balloon = _object("balloon", "balloon", start=(0.0, 1.3, 0.5))
    scene = Scene([balloon, box, human])
    scene.update(0.0)
    scene.attach("human", "r_hand", "box")
    scene.attach("box", "global_motion", "balloon")
    assert scene.order() == ["human", "box", "balloon"]
    rel = np.linalg.inv(box.posture.gm) @ balloon.posture.gm
    for k in range(1, 61):
        scene.update(k * DT)
        np.testing.assert_allclose(balloon.posture.gm, box.posture.gm @ rel, atol=1e-12)
    with pytest.raises(AttachmentError, match="cycle: human -> box -> balloon -> human"):
        scene.attach("balloon", "balloon_knot", "human")
    with pytest.raises(AttachmentError, match="already carried by 'human'"):
        scene.attach("balloon", "balloon_knot", "box")


def test_roles_reverse_and_detach_leaves_the_agent_where_it_is(skeleton):
    human = _human(skeleton)
    balloon = _object("balloon", "balloon", velocity=(0.0, 0.5, 0.0), start=(0.2, 1.4, 0.3))
    scene = Scene([human, balloon])
    scene.update(0.0)
    scene.attach("human", "r_hand", "balloon")
    for k in range(1, 31):
        scene.update(k * DT)
    scene.detach("balloon")
    held = balloon.posture.gm[:3, 3].copy()
    scene.update(31 * DT)
    # detached: it moves on by its own motion from where it was (0.5 m/s), no jump
    assert np.linalg.norm(balloon.posture.gm[:3, 3] - held) < 0.5 * DT * 1.5 + 1e-9
    # the balloon lifts the human: the human now follows the balloon's knot
    scene.attach("balloon", "balloon_knot", "human")
    knot = balloon.skeleton.resolve_node("balloon_knot")
    start = human.posture.gm[:3, 3].copy()
    relative = np.linalg.inv(balloon.kinematics.global_[knot]) @ human.posture.gm
    for k in range(32, 152):
        scene.update(k * DT)
        np.testing.assert_allclose(human.posture.gm,
                                   balloon.kinematics.global_[knot] @ relative, atol=1e-12)
    assert scene.order() == ["balloon", "human"]
    assert np.linalg.norm(human.posture.gm[:3, 3] - start) > 0.5  # carried away


def test_unknown_agents_and_nodes_are_named(skeleton):
    scene = Scene([_human(skeleton), _object("box", "box")])
    scene.update(0.0)
    with pytest.raises(AttachmentError, match="no agent 'crate'"):
        scene.attach("human", "r_hand", "crate")
    with pytest.raises(AttachmentError, match="no joint, segment or node 'claw'"):
        scene.attach("human", "claw", "box")
    with pytest.raises(AttachmentError, match="is not attached"):
        scene.detach("box")


def test_scene_update_gives_the_postures_of_one_update_per_agent_in_chain_order(skeleton):
    """Scene.update runs update_agents (the forward kinematics batched): the postures
    of agent.update one by one in chain order, through an attachment chain, a detach
    and a role reversal (a carried agent's location to rounding: it is its carrier's
    node, computed by the batch)."""
    def build():
        people = [_human(skeleton) for _ in range(9)]
        for k, person in enumerate(people):
            person.name = f"human{k}"
        box = _object("box", "box", velocity=(0.4, 0.0, 0.0))
        balloon = _object("balloon", "balloon", velocity=(0.0, 0.3, 0.0),
                          start=(0.0, 1.3, 0.5))
        scene = Scene([balloon, box, *people])
        scene.update(0.0)
        scene.attach("human8", "r_hand", "box")
        scene.attach("box", "global_motion", "balloon")
        return scene

    batched, single = build(), build()
    for k in range(1, 90):
        t = k * DT
        if k == 40:
            for scene in (batched, single):
                scene.detach("balloon")
        if k == 60:
            for scene in (batched, single):
                scene.attach("balloon", "balloon_knot", "human3")
        got = batched.update(t)
        assert list(got) == batched.order()
        want = {name: single.agents[name].update(t) for name in single.order()}
        for name, posture in got.items():
            carried = name in batched.links or name == "balloon"
            tolerance = 1e-12 if carried else 0.0
            np.testing.assert_allclose(posture.dof, want[name].dof, rtol=0, atol=tolerance)
            np.testing.assert_allclose(posture.gm, want[name].gm, rtol=0, atol=tolerance)
            np.testing.assert_allclose(batched.agents[name].kinematics.global_,
                                       single.agents[name].kinematics.global_,
                                       rtol=0, atol=1e-12)
            assert batched.agents[name].posture is posture
