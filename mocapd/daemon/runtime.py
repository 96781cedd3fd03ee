"""What the daemon keeps about each agent, shared by the loop, the service and the
control server (a module of its own so that none of them imports another for it)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from mocapd.animation.frame_consumer import FrameConsumer
from mocapd.daemon.config import AgentConfig


@dataclass
class PendingStart:
    """A configured ``start = true`` waiting for its action's calibration."""

    weight: float
    duration: float
    priority: int
    mode: str | None
    location: str | None = None
    root: str | None = None


@dataclass
class AgentRuntime:
    """An agent and what the loop keeps about it."""

    agent: Any
    config: AgentConfig
    #: the agent's frame consumers (actions fed by devices) by name
    consumers: dict[str, FrameConsumer] = field(default_factory=dict)
    #: device name -> frame consumers fed by it
    listeners: dict[str, list[FrameConsumer]] = field(default_factory=dict)
    due: float = 0.0
    pending_starts: dict[str, PendingStart] = field(default_factory=dict)
    action_states: tuple = ()
    #: the frame consumer being calibrated, if any
    calibrating: FrameConsumer | None = None
    last_calibration: dict[str, Any] = field(default_factory=dict)
    #: the last buffered sequence planned (what was done, the depths)
    last_buffer: dict[str, Any] = field(default_factory=dict)
    #: planned commands (a buffered sequence) run before each evaluation
    sequencer: Any = None
    #: skeleton version last published, when (loop clock), and whether a republish waits
    #: for its interval (``loop.SKELETON_REPUBLISH_INTERVAL_S``)
    skeleton_version: int = -1
    skeleton_sent_at: float = -math.inf
    skeleton_pending: bool = False
    #: smoothed interval between frame-driven evaluations (s), 0 before the second
    frame_interval: float = 0.0
    last_triggered: float | None = None

    @property
    def name(self) -> str:
        return self.agent.name
