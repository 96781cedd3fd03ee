"""Batch evaluation of many agents gives what per-agent evaluation gives.

``update_states`` (one batch FK for several kinematic states) and ``update_agents``
(every agent's frame, then the FK batched per skeleton) against ``state.update`` and
``agent.update`` one by one: the same postures, kinematic states within 1e-12.
"""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.animation.agent import Agent, update_agents
from mocapd.animation.attachment import Scene
from mocapd.animation.kinematics import KinematicState, update_states
from mocapd.models.humanoid import build_humanoid
from mocapd.models.objects import load_object
from mocapd.rotations import quat_to_matrix

RNG = np.random.default_rng(20261223)


def _random_gms(n: int) -> np.ndarray:
    q = RNG.normal(size=(n, 4))
    gms = np.tile(np.eye(4), (n, 1, 1))
    gms[:, :3, :3] = quat_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))
    gms[:, :3, 3] = RNG.normal(size=(n, 3))
    return gms


def _assert_states_close(got: KinematicState, want: KinematicState) -> None:
    np.testing.assert_allclose(got.global_, want.global_, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(got.local, want.local)
    np.testing.assert_allclose(got.global_inverse, want.global_inverse, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.local_inverse, want.local_inverse, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(got.dof, want.dof)
    np.testing.assert_array_equal(got.gm, want.gm)


@pytest.mark.parametrize("count", [1, 5, 8, 30])
def test_update_states_equals_one_update_per_state(count: int) -> None:
    human = build_humanoid()
    lo, hi = human.dof_limits.T
    dofs = RNG.uniform(lo, hi, (count, human.n_dof))
    gms = _random_gms(count)
    batch = [KinematicState(human) for _ in range(count)]
    single = [KinematicState(human) for _ in range(count)]
    update_states(batch, dofs, gms)
    for i in range(count):
        single[i].update(dofs[i], gms[i])
        _assert_states_close(batch[i], single[i])
    dofs[:] = 0.0  # the states hold their own copies
    assert not np.array_equal(batch[-1].dof, dofs[-1])


def test_update_states_refuses_mixed_skeletons_and_bad_shapes() -> None:
    human, box = build_humanoid(), load_object("box")
    with pytest.raises(ValueError, match="same skeleton"):
        update_states([KinematicState(human), KinematicState(box)],
                      np.zeros((2, human.n_dof)), np.tile(np.eye(4), (2, 1, 1)))
    with pytest.raises(ValueError, match="dof must be"):
        update_states([KinematicState(human)] * 9, np.zeros((8, human.n_dof)),
                      np.tile(np.eye(4), (9, 1, 1)))


def _make_agent(name: str, skeleton, k: int) -> Agent:
    agent = Agent(name, skeleton)
    if skeleton.n_dof > 10:
        agent.create_action("oscillate", "arm", parts=["L_U_ARM", "L_L_ARM"],
                            amplitude=0.2 + 0.05 * k, frequency=0.5 + 0.1 * k)
        agent.create_action("breathing", "breath")
        agent.create_action("nod", "nod", count=0)
        agent.start("arm", duration=0.2)
        agent.start("breath", duration=0.0)
        agent.start("nod", duration=0.1)
    agent.create_action("spin", "spin", speed=0.3 + 0.1 * k)
    agent.start("spin", duration=0.0)
    return agent


def _crowd(tag: str) -> list[Agent]:
    human, box = build_humanoid(), load_object("box")
    return ([_make_agent(f"{tag}{k}", human, k) for k in range(12)]
            + [_make_agent(f"{tag}box{k}", box, k) for k in range(9)])


def test_update_agents_gives_the_postures_of_per_agent_updates() -> None:
    batch, single = _crowd("b"), _crowd("s")
    for frame in range(80):
        t = frame / 120.0
        if frame == 30:
            for crowd in (batch, single):
                crowd[3].stop("arm", duration=0.1)
                crowd[5].modify("spin", weight=0.5, duration=0.2)
        got = update_agents(batch, t)
        want = [agent.update(t) for agent in single]
        for b, s, p, q in zip(batch, single, got, want, strict=True):
            np.testing.assert_array_equal(p.dof, q.dof)
            np.testing.assert_array_equal(p.gm, q.gm)
            assert b.posture is p
            assert b.effective_weights() == s.effective_weights()
            np.testing.assert_allclose(b.kinematics.global_, s.kinematics.global_,
                                       rtol=0, atol=1e-12)


def test_an_agent_carried_by_one_before_it_follows_its_node_of_this_frame() -> None:
    """The carried box reads its carrier's FK of the same frame in a batch too."""
    def scene(tag: str) -> tuple[list[Agent], Scene]:
        human = build_humanoid()
        people = [_make_agent(f"{tag}{k}", human, k) for k in range(10)]
        box = _make_agent(f"{tag}box", load_object("box"), 0)
        agents = [*people, box]
        s = Scene(agents)
        for agent in agents:
            agent.update(0.0)
        s.attach(f"{tag}9", "l_hand", f"{tag}box")
        return [agents[i] for i in [agents.index(s.agents[n]) for n in s.order()]], s

    batch, _ = scene("b")
    _, reference = scene("s")
    assert batch[-1].name == "bbox"
    for frame in range(1, 40):
        t = frame / 120.0
        got = update_agents(batch, t)
        want = reference.update(t)
        for agent, posture in zip(batch, got, strict=True):
            other = want["s" + agent.name[1:]]
            np.testing.assert_allclose(posture.dof, other.dof, rtol=0, atol=1e-12)
            np.testing.assert_allclose(posture.gm, other.gm, rtol=0, atol=1e-12)
        hand = batch[-2].kinematics.global_[batch[-2].skeleton.resolve_node("l_hand")]
        carried = batch[-1].corrections[-1]
        np.testing.assert_allclose(got[-1].gm, hand @ carried.relative, rtol=0, atol=1e-12)
