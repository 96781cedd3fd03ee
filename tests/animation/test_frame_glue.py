"""The agent's frame as one function (``Agent.update`` runs it, ``_frame`` without the
forward kinematics) and ``joint_positions``' view made once per rows array.

Against :class:`ReferenceAgent` (the frozen frame) and the numpy forward kinematics, on
both FK paths: the same postures to the bit, weights, states and faults; a posture kept
across frames stays what it was (the frame allocates its output anew: callers keep
them); ``joint_positions`` a fresh array equal to the global transforms' origins, also
on a subclass's frame and through :func:`update_agents`.
"""

from __future__ import annotations

import numpy as np
from reference_agent import ReferenceAgent

from mocapd.animation.agent import Agent, update_agents
from mocapd.animation.kinematics import forward_kinematics
from mocapd.animation.skeleton import Posture
from mocapd.models.humanoid import build_humanoid


class _SubclassFrame(Agent):
    """An agent whose own frame wraps the agent's (``update`` takes its other path)."""

    def _frame(self, t: float, fk: bool = False) -> Posture:
        return super()._frame(t, fk)


def _animate(agent: Agent) -> None:
    agent.create_action("oscillate", "arm", parts=["L_U_ARM", "L_L_ARM"], amplitude=0.3,
                        frequency=0.7)
    agent.create_action("breathing", "breath")
    agent.create_action("spin", "spin", speed=0.4)
    agent.start("arm", duration=0.2)
    agent.start("breath", duration=0.0)
    agent.start("spin", duration=0.1)


def test_frames_equal_the_reference_and_kept_postures_stay(fk_path: str) -> None:
    human = build_humanoid()
    agents = [Agent("new", human), ReferenceAgent("old", human),
              _SubclassFrame("sub", human), Agent("batched", human)]
    for agent in agents:
        _animate(agent)
    kept: list[tuple[Posture, bytes, bytes, np.ndarray, bytes]] = []
    for frame in range(90):
        t = frame / 64.0 if frame != 40 else float("nan")   # a bad time is counted
        if frame == 30:
            for agent in agents:
                agent.stop("arm", duration=0.15)
                agent.modify("spin", weight=0.5, duration=0.2)
        postures = [agent.update(t) for agent in agents[:3]]
        postures += update_agents(agents[3:], t)
        want = postures[1]
        for agent, posture in zip(agents, postures, strict=True):
            assert agent.posture is posture
            assert posture.dof.tobytes() == want.dof.tobytes(), (agent.name, frame)
            assert posture.gm.tobytes() == want.gm.tobytes(), (agent.name, frame)
            assert agent.effective_weights() == agents[1].effective_weights()
            assert [a.state for a in agent.actions.values()] == \
                [a.state for a in agents[1].actions.values()]
            assert agent.faults.snapshot() == agents[1].faults.snapshot()
            joints = agent.kinematics.joint_positions()
            fk = forward_kinematics(human, posture.dof, posture.gm)[:, :3, 3]
            np.testing.assert_allclose(joints, fk, rtol=0.0, atol=1e-12)
            again = agent.kinematics.joint_positions()
            assert again is not joints and np.shares_memory(again, joints) is False
        new = postures[0]
        joints = agents[0].kinematics.joint_positions()
        kept.append((new, new.dof.tobytes(), new.gm.tobytes(), joints, joints.tobytes()))
    for posture, dof, gm, joints, joint_bytes in kept:
        assert posture.dof.tobytes() == dof and posture.gm.tobytes() == gm
        assert joints.tobytes() == joint_bytes
