"""The name a recording that replaces a file is written under until it ends.

``take.mcr.gz`` is recorded as ``take.partial.mcr.gz`` and ``take.bvh`` as
``take.partial.bvh`` (``.partial`` before the format suffix, which the readers choose the
format by), numbered (``take.partial-2.bvh``) while one of that name is there: an earlier
recording's that did not end, which is kept.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

#: the tag before the format suffix
PARTIAL = "partial"


def free_partial_name(path: Path, suffix: str, taken: Callable[[Path], bool]) -> Path:
    """The first ``<stem>.partial[-N]<suffix>`` beside ``path`` for which ``taken`` is
    False (``suffix``: the format suffix ``path`` ends with, e.g. ``.mcr.gz``)."""
    stem = path.name[:len(path.name) - len(suffix)]
    number = 1
    while True:
        tag = PARTIAL if number == 1 else f"{PARTIAL}-{number}"
        candidate = path.with_name(f"{stem}.{tag}{suffix}")
        if not taken(candidate):
            return candidate
        number += 1
