"""The daemon's outputs, by agent: built from the config, handed every posture."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from mocapd.outputs.base import Output, output_class

log = logging.getLogger(__name__)


class OutputHub:
    """Every configured output, grouped by the agent whose postures it sends.

    ``entries`` are ``(kind, agent, settings)`` as the config checked them; ``skeletons``
    maps agent names to skeletons. An output whose :meth:`Output.posture` raises is
    counted (``failures``) and logged once; the loop goes on.
    """

    def __init__(self, entries: list[tuple[str, str, dict[str, Any]]],
                 skeletons: dict[str, Any]) -> None:
        self.by_agent: dict[str, list[Output]] = {}
        self.failures = 0
        for kind, agent, settings in entries:
            output = output_class(kind)(agent, settings, skeletons[agent])
            self.by_agent.setdefault(agent, []).append(output)

    @property
    def outputs(self) -> list[Output]:
        """Every output."""
        return [o for outs in self.by_agent.values() for o in outs]

    def open(self) -> None:
        """Open every output (loop thread)."""
        for output in self.outputs:
            output.open()

    def wants(self, agent: str) -> bool:
        """Whether any output sends ``agent``'s postures."""
        return agent in self.by_agent

    def posture(self, agent: str, node_world: np.ndarray, time_s: float) -> None:
        """Hand one published posture of ``agent`` to its outputs."""
        for output in self.by_agent.get(agent, ()):
            try:
                output.posture(node_world, time_s)
            except Exception:  # a bug in an output plugin must not stop the loop
                self.failures += 1
                output.errors += 1
                if self.failures == 1:
                    log.exception("output %s of agent %s failed", output.kind, agent)

    def close(self) -> None:
        """Close every output."""
        for output in self.outputs:
            output.close()
