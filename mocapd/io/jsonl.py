"""Postures as JSON lines: a header line, then one line per frame.

The format (``docs/scenario.md``, "JSON lines output"):

- line 1: ``{"type": "header", "format": "mocapd-postures", "version": 1, "agent": ...,
  "skeleton": ..., "n_dof": ..., "dof_names": [...], "rate": ..., "source": ...}``
- then per frame: ``{"type": "frame", "frame": k, "t": seconds, "dof": [radians...],
  "gm": [[4 rows of 4]], "weights": {action: {"weight": w, "state": ..., "parts":
  {part: w}}}}``. ``gm`` is the Global Motion matrix row by row (column vectors:
  ``gm[i][3]`` is the translation). ``weight`` is the action's effective weight (its
  largest over its scope; 0 when not running); ``parts`` is only present when the
  effective weight differs between the action's DOF (a takeover on some parts).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import IO, Any

import numpy as np

from mocapd.animation.agent import Agent

FORMAT = "mocapd-postures"
VERSION = 1
# Effective weights closer than this over a scope are "the same weight".
_UNIFORM = 1e-12


def action_weights(agent: Agent) -> dict[str, dict[str, Any]]:
    """Per action of ``agent``: effective weight, state and, if they differ, per-part weights."""
    weights = agent.effective_weights()
    out: dict[str, dict[str, Any]] = {}
    for name, action in agent.actions.items():
        entry: dict[str, Any] = {"weight": weights[name], "state": action.state.value}
        scope = action.scope
        if action.running:
            slots = scope.effective
            if scope.drives_location:
                slots = np.append(slots, scope.gm_effective)
            if slots.size and float(slots.max() - slots.min()) > _UNIFORM:
                entry["parts"] = agent.part_weights(name)
        out[name] = entry
    return out


class PostureJsonlWriter:
    """Writes an agent's postures as JSON lines (see the module doc); a context manager."""

    def __init__(self, path: str | Path, agent: Agent, rate: float, source: str = "") -> None:
        self.path = Path(path)
        self.frames = 0
        self._file: IO[str] = self.path.open("w", encoding="utf-8")
        skeleton = agent.skeleton
        self._write({"type": "header", "format": FORMAT, "version": VERSION,
                     "agent": agent.name, "skeleton": skeleton.name,
                     "skeleton_version": skeleton.version, "n_dof": skeleton.n_dof,
                     "dof_names": list(skeleton.dof_names), "rate": rate,
                     "actions": {n: a.kind for n, a in agent.actions.items()},
                     "source": source})

    def _write(self, record: dict[str, Any]) -> None:
        self._file.write(json.dumps(record, separators=(",", ":")) + "\n")

    def write_frame(self, frame: int, t: float, agent: Agent) -> None:
        """One line: time, DOF vector, GM matrix and the actions' weights."""
        posture = agent.posture
        self._write({"type": "frame", "frame": frame, "t": t,
                     "dof": posture.dof.tolist(), "gm": posture.gm.tolist(),
                     "weights": action_weights(agent)})
        self.frames += 1

    def close(self) -> None:
        """Flush and close the file."""
        self._file.close()

    def __enter__(self) -> PostureJsonlWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
