"""Action plugins: specialised actions registered as entry points (group ``mocapd.actions``).

An action provider ships a package whose metadata names, in group ``mocapd.actions``,
``kind = "package.module:ActionClass"``; once installed (or on ``sys.path`` with its
``.dist-info``), agents create it by kind without any change to mocapd. The entry points
are read once per process; :func:`refresh` reads them again.
"""

from __future__ import annotations

import logging
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from mocapd.animation.action import Action, ActionError
from mocapd.entry_groups import forget, group_entry_points

log = logging.getLogger(__name__)

GROUP = "mocapd.actions"


class UnknownActionKind(ActionError, LookupError):
    """No action plugin of that kind is installed (or it cannot be loaded)."""


_loaded: dict[str, type[Action]] = {}


def _entry_points() -> dict[str, EntryPoint]:
    """The group's entry points, read once per process (see :func:`refresh`)."""
    return group_entry_points(GROUP, entry_points)


def refresh() -> None:
    """Read the entry points again: for a plugin installed while the process runs."""
    forget(GROUP)
    _loaded.clear()


def _load(ep: EntryPoint) -> type[Action]:
    cls = _loaded.get(ep.name)
    if cls is not None:
        return cls
    try:
        cls = ep.load()
    except Exception as exc:
        raise UnknownActionKind(
            f"action plugin '{ep.name}' ({ep.value}) cannot be loaded: {exc!r}"
        ) from exc
    if not (isinstance(cls, type) and issubclass(cls, Action)):
        raise UnknownActionKind(
            f"action plugin '{ep.name}' ({ep.value}) is not an Action subclass"
        )
    _loaded[ep.name] = cls
    return cls


def action_kinds() -> list[str]:
    """The names of the registered action kinds (loadable or not), sorted."""
    return sorted(_entry_points())


def action_classes() -> dict[str, type[Action]]:
    """Every loadable action class by kind; broken plugins are logged and left out."""
    out: dict[str, type[Action]] = {}
    for name, ep in sorted(_entry_points().items()):
        try:
            out[name] = _load(ep)
        except UnknownActionKind as exc:
            log.warning("%s", exc)
    return out


def describe_actions() -> dict[str, dict[str, Any]]:
    """JSON-able descriptions (doc, modes, parameters) of every loadable action kind."""
    out = {}
    for kind, cls in action_classes().items():
        describe = getattr(cls, "describe", None)
        out[kind] = describe() if describe else {"kind": kind, "params": []}
    return out


def action_class(kind: str) -> type[Action]:
    """The class registered as ``kind``; a clear error lists the known kinds."""
    eps = _entry_points()
    if not isinstance(kind, str) or kind not in eps:
        known = ", ".join(sorted(eps)) or "none"
        raise UnknownActionKind(f"unknown action kind {kind!r}; known kinds: {known}")
    return _load(eps[kind])


def create_action(kind: str, name: str, skeleton: Any, **params: Any) -> Action:
    """A new action of plugin ``kind`` called ``name`` for ``skeleton``."""
    return action_class(kind)(name, skeleton, **params)
