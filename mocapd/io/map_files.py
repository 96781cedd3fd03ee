"""Map files: a TOML file, or the name of one shipped in a ``mocapd/data`` folder.

Joint maps (``mocapd/data/joint_maps``, BVH in) and rig maps (``mocapd/data/rigs``,
motion out) are both given as a path or a shipped name; this reads either, with errors
that name the file.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Any


class MapFileError(ValueError):
    """A map that cannot be found or read; the message names the file."""


def shipped_maps(folder: str) -> list[str]:
    """Names of the ``.toml`` maps shipped in ``mocapd/data/<folder>``."""
    return sorted(r.name.removesuffix(".toml")
                  for r in (resources.files("mocapd.data") / folder).iterdir()
                  if r.name.endswith(".toml"))


def read_map_file(path_or_name: str | Path, folder: str, what: str) -> tuple[dict[str, Any], str]:
    """``(the parsed TOML, its source name)`` of a map file, or of the shipped map
    ``mocapd/data/<folder>/<name>.toml`` when ``path_or_name`` is no ``.toml`` file that
    exists. ``what`` names the kind of map in errors ("joint map", "rig map")."""
    p = Path(path_or_name)
    if p.suffix != ".toml" and not p.exists():
        resource = resources.files("mocapd.data") / folder / f"{path_or_name}.toml"
        if not resource.is_file():
            raise MapFileError(f"no {what} {str(path_or_name)!r} (shipped: "
                               f"{', '.join(shipped_maps(folder))}; or a .toml file)")
        text, source = resource.read_text(encoding="utf-8"), f"{folder}/{p.name}.toml"
    else:
        try:
            text, source = p.read_text(encoding="utf-8"), str(p)
        except OSError as exc:
            raise MapFileError(f"{p}: cannot read: {exc.strerror or exc}") from None
    try:
        return tomllib.loads(text), source
    except tomllib.TOMLDecodeError as exc:
        raise MapFileError(f"{source}: invalid TOML: {exc}") from None
