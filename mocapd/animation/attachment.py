"""Agent attachment (paper section 4.3): one agent carried by a node of another.

``scene.attach(active, node, passive)`` freezes the passive agent's placement relative
to the active agent's node as it is at that moment; from then on the passive agent's
location follows the node, whatever its own actions say about the location (it keeps
animating its own DOF: a balloon's string still swings). Roles can reverse (the balloon
lifts the human), attachments chain (a box held by a human holds a balloon), and a
cycle is refused with an error naming the chain. :meth:`Scene.update` evaluates the
agents in chain order within one frame, actives before their passives, so a passive
agent follows its node of the same frame (no one-frame lag). After ``detach`` the
passive agent stays where it is, and its own actions move it on from there: each
frame's change of their location (translation in the world, turn in the world) is
applied to the placement it was let go at.

The attachment is a correction (:class:`Attached`) in the passive agent's list, run
after the others, so that floor contact or a motion-flow root of the passive agent
cannot take it off its node.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from mocapd.animation.agent import update_agents
from mocapd.animation.correction import Correction
from mocapd.animation.skeleton import Posture
from mocapd.rotations import rigid_inverse


class AttachmentError(ValueError):
    """An attachment that cannot be made (a cycle, an unknown agent or node)."""


class Attached(Correction):
    """The passive side of an attachment: its GM follows ``active``'s ``node``."""

    def __init__(self) -> None:
        self.active: Any = None
        self.node = -1
        self.relative = np.eye(4)
        self._carried: np.ndarray | None = None   # the last placement the node gave
        self._raw: np.ndarray | None = None       # the agent's own location then

    @property
    def attached(self) -> bool:
        """Whether an active agent carries the passive one now."""
        return self.active is not None

    @property
    def reads_other_agents(self) -> bool:
        """While attached, :meth:`apply` reads the carrier's node of this frame."""
        return self.active is not None

    def apply(self, agent: Any, posture: Posture) -> Posture:
        if self.active is not None:
            carried = self.active.kinematics.global_[self.node] @ self.relative
            self._carried, self._raw = carried, posture.gm.copy()
            return Posture(posture.dof, carried)
        if self._carried is None or self._raw is None:
            return posture
        # let go: its own location's change since then, in the world, from there
        own = posture.gm
        out = np.eye(4)
        out[:3, :3] = own[:3, :3] @ self._raw[:3, :3].T @ self._carried[:3, :3]
        out[:3, 3] = self._carried[:3, 3] + own[:3, 3] - self._raw[:3, 3]
        return Posture(posture.dof, out)

    def release(self) -> None:
        """Detach: from now on the agent moves on from where it was carried to."""
        self.active, self.node = None, -1


class Scene:
    """Agents that may carry one another, updated in chain order."""

    def __init__(self, agents: Iterable[Any] = ()) -> None:
        self.agents: dict[str, Any] = {}
        #: passive agent name -> (active agent name, node index)
        self.links: dict[str, tuple[str, int]] = {}
        for agent in agents:
            self.add(agent)

    def add(self, agent: Any) -> Any:
        """Take ``agent`` into the scene (names are unique)."""
        if agent.name in self.agents:
            raise AttachmentError(f"the scene has an agent called {agent.name!r}")
        self.agents[agent.name] = agent
        return agent

    def _agent(self, name: str) -> Any:
        try:
            return self.agents[name]
        except (KeyError, TypeError):
            raise AttachmentError(f"no agent {name!r} in the scene (agents: "
                                  f"{', '.join(self.agents) or 'none'})") from None

    def chain(self, name: str) -> list[str]:
        """``name`` and the agents that carry it, innermost first."""
        out = [name]
        while out[-1] in self.links:
            out.append(self.links[out[-1]][0])
        return out

    def attach(self, active: str, node: str, passive: str,
               relative: np.ndarray | None = None) -> None:
        """Carry ``passive`` by ``active``'s ``node`` (joint, segment or node name),
        keeping their relative placement as it is now, or at ``relative`` (4, 4: the
        passive's GM in the node's frame)."""
        carrier, carried = self._agent(active), self._agent(passive)
        if active == passive:
            raise AttachmentError(f"agent {active!r} cannot carry itself")
        if passive in self.links:
            raise AttachmentError(f"agent {passive!r} is already carried by "
                                  f"{self.links[passive][0]!r}; detach it first")
        holders = self.chain(active)
        if passive in holders:
            loop = " -> ".join([passive, *holders[: holders.index(passive)][::-1], passive])
            raise AttachmentError(f"attaching {passive!r} to {active!r} would make a cycle: "
                                  f"{loop}")
        try:
            index = carrier.skeleton.resolve_node(node)
        except ValueError as exc:
            raise AttachmentError(str(exc)) from None
        if carried.skeleton.gm_node < 0:
            raise AttachmentError(f"agent {passive!r} has no Global Motion node to carry")
        hook = self._hook(carried)
        carried.corrections.remove(hook)  # last: nothing may take it off its node
        carried.corrections.append(hook)
        node_pose = carrier.kinematics.global_[index]
        hook.relative = rigid_inverse(node_pose) @ carried.posture.gm if relative is None \
            else np.array(relative, dtype=float)
        hook.active, hook.node = carrier, index
        self.links[passive] = (active, index)

    def detach(self, passive: str) -> None:
        """Let ``passive`` go where it is (its own actions drive its location again,
        from there)."""
        self._agent(passive)
        if passive not in self.links:
            raise AttachmentError(f"agent {passive!r} is not attached")
        self._hook(self.agents[passive]).release()
        del self.links[passive]

    @staticmethod
    def _hook(agent: Any) -> Attached:
        for correction in agent.corrections:
            if isinstance(correction, Attached):
                return correction
        hook = Attached()
        agent.corrections.append(hook)
        return hook

    def order(self) -> list[str]:
        """The agents in update order: every active agent before what it carries."""
        depth = {name: len(self.chain(name)) for name in self.agents}
        return sorted(self.agents, key=lambda name: depth[name])

    def update(self, t: float) -> dict[str, Posture]:
        """Every agent's posture at ``t``, in chain order.

        Through :func:`mocapd.animation.agent.update_agents`: the postures of one
        ``update`` per agent in that order, the forward kinematics batched across the
        agents of a skeleton (a carried agent still reads its carrier's of this frame).
        """
        names = self.order()
        postures = update_agents([self.agents[name] for name in names], t)
        return dict(zip(names, postures, strict=True))
