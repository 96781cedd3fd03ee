"""The output plugin interface and its registry (entry-point group ``mocapd.outputs``)."""

from __future__ import annotations

from importlib.metadata import EntryPoint, entry_points
from typing import Any, ClassVar

import numpy as np

from mocapd.entry_groups import forget, group_entry_points

GROUP = "mocapd.outputs"


class OutputError(ValueError):
    """A bad output setting: ``key`` names it (for the config's located error)."""

    def __init__(self, key: str | None, message: str) -> None:
        super().__init__(message)
        self.key = key
        self.message = message


class Output:
    """One configured output of one agent.

    A plugin subclasses this: :meth:`check_settings` validates the ``[[outputs]]`` table
    (without side effects, at config load), the constructor takes the checked settings
    and the agent's skeleton, :meth:`open` runs in the loop thread before the first
    posture, :meth:`posture` per published posture (it must not block), :meth:`close`
    at the end. ``sent`` and ``errors`` count messages and failed sends.
    """

    kind: ClassVar[str] = ""
    #: the settings keys every output has (the plugin's own come on top)
    COMMON_KEYS: ClassVar[frozenset[str]] = frozenset({"kind", "agent"})

    def __init__(self, agent: str, settings: dict[str, Any], skeleton: Any) -> None:
        self.agent = agent
        self.settings = settings
        self.skeleton = skeleton
        self.sent = 0
        self.errors = 0

    @classmethod
    def check_settings(cls, settings: dict[str, Any], skeleton: Any) -> dict[str, Any]:
        """The settings with defaults filled in; :class:`OutputError` for a bad one."""
        return dict(settings)

    def open(self) -> None:
        """Acquire sockets (called in the loop thread)."""

    def posture(self, node_world: np.ndarray, time_s: float) -> None:
        """Send one posture: ``node_world`` (n_nodes, 4, 4) world transforms of the
        agent's nodes, ``time_s`` the agent's time."""
        raise NotImplementedError

    def close(self) -> None:
        """Release sockets."""

    def describe(self) -> dict[str, Any]:
        """Counters and target for status and logs."""
        return {"kind": self.kind, "agent": self.agent, "sent": self.sent,
                "errors": self.errors}


def _entry_points() -> dict[str, EntryPoint]:
    return group_entry_points(GROUP, entry_points)


def refresh() -> None:
    """Read the entry points again (a plugin installed while the process runs)."""
    forget(GROUP)


def output_kinds() -> list[str]:
    """The registered output kinds, sorted."""
    return sorted(_entry_points())


def output_class(kind: str) -> type[Output]:
    """The class registered as ``kind``; :class:`OutputError` (key ``kind``) lists the
    known kinds or says why the plugin does not load."""
    eps = _entry_points()
    if not isinstance(kind, str) or kind not in eps:
        raise OutputError("kind", f"unknown output kind {kind!r}; known kinds: "
                                  f"{', '.join(sorted(eps)) or 'none'}")
    try:
        cls = eps[kind].load()
    except Exception as exc:
        raise OutputError("kind", f"output plugin {kind!r} ({eps[kind].value}) cannot be "
                                  f"loaded: {exc!r}") from exc
    if not (isinstance(cls, type) and issubclass(cls, Output)):
        raise OutputError("kind", f"output plugin {kind!r} is not an Output subclass")
    return cls
