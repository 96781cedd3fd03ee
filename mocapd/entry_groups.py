"""Plugin entry points, read once per process: the one lookup every plugin registry uses.

Actions, drivers, simulators, links and outputs are found through entry-point groups
(``mocapd.actions``, ``mocapd.drivers``...). Reading the installed distributions' metadata
is slow, so each group is read once; :func:`forget` makes the next lookup read it again
(after a plugin was installed while the process runs). Where two distributions register
the same name, the first wins, as for console scripts.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable
from importlib.metadata import EntryPoint, entry_points

_found: dict[str, dict[str, EntryPoint]] = {}


def group_entry_points(group: str, read: Callable[..., Iterable[EntryPoint]] = entry_points,
                       ) -> dict[str, EntryPoint]:
    """The entry points of ``group`` by name, read once per process with ``read``
    (``importlib.metadata.entry_points``; a registry passes its own reference so a test
    can replace what one registry sees)."""
    found = _found.get(group)
    if found is None:
        found = {}
        for ep in read(group=group):
            found.setdefault(ep.name, ep)
        _found[group] = found
    return found


def forget(group: str | None = None) -> None:
    """Read ``group`` (or every group) again at the next lookup."""
    importlib.invalidate_caches()
    if group is None:
        _found.clear()
    else:
        _found.pop(group, None)
