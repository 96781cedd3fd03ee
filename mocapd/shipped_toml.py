"""TOML descriptions given as a file or as the name of one shipped in ``mocapd/data``.

Joint maps (``joint_maps``, BVH in), rig maps (``rigs``, motion out) and object agents
(``objects``) are each named by a path or a shipped name; this reads either, with errors
that name the file. A leaf: the standard library only.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Any


class ShippedTomlError(ValueError):
    """A description that cannot be found or read; the message names the file."""


def shipped_names(folder: str) -> list[str]:
    """Names of the ``.toml`` files shipped in ``mocapd/data/<folder>``."""
    return sorted(r.name.removesuffix(".toml")
                  for r in (resources.files("mocapd.data") / folder).iterdir()
                  if r.name.endswith(".toml"))


def read_shipped_toml(path_or_name: str | Path, folder: str, what: str,
                      ) -> tuple[dict[str, Any], str]:
    """``(the parsed TOML, its source name)`` of a file, or of the shipped
    ``mocapd/data/<folder>/<name>.toml`` when ``path_or_name`` is no ``.toml`` file that
    exists. ``what`` names the kind of description in errors ("joint map", "object")."""
    p = Path(path_or_name)
    if p.suffix != ".toml" and not p.exists():
        resource = resources.files("mocapd.data") / folder / f"{path_or_name}.toml"
        if not resource.is_file():
            raise ShippedTomlError(f"no {what} {str(path_or_name)!r} (shipped: "
                               f"{', '.join(shipped_names(folder))}; or a .toml file)")
        text, source = resource.read_text(encoding="utf-8"), f"{folder}/{p.name}.toml"
    else:
        try:
            text, source = p.read_text(encoding="utf-8"), str(p)
        except OSError as exc:
            raise ShippedTomlError(f"{p}: cannot read: {exc.strerror or exc}") from None
    try:
        return tomllib.loads(text), source
    except tomllib.TOMLDecodeError as exc:
        raise ShippedTomlError(f"{source}: invalid TOML: {exc}") from None
