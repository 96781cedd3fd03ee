"""The correction hook: a step applied to an agent's blended posture (paper section 4).

Corrections run after blending, before forward kinematics, in the order of the agent's
``corrections`` list: the motion-flow root (:mod:`mocapd.animation.motion_flow`, put
first when an action asks for one), floor contact
(:mod:`mocapd.animation.floor_contact`), then the attachment
(:mod:`mocapd.animation.attachment`, kept last: a carried agent stays on its node).
A module of its own so that the agent and the corrections import it without importing
each other.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

from mocapd.animation.skeleton import Posture


class Correction(ABC):
    """A step applied to the blended posture before forward kinematics.

    Corrections run in list order; each returns the posture to hand to the next. A
    state-dependent action sees the corrected posture on the next frame.
    """

    @abstractmethod
    def apply(self, agent: Any, posture: Posture) -> Posture:
        """Return the corrected posture (a new object or ``posture`` itself)."""

    @property
    def reads_other_agents(self) -> bool:
        """Whether :meth:`apply` reads another agent's forward kinematics of the same
        frame (an attachment): a batch update gives the agents before this one their
        FK first (:func:`mocapd.animation.agent.update_agents`)."""
        return False
