"""What Python's ``mocapd.protocol`` makes of frames, for the JavaScript client's tests.

``decode FRAME [SKELETON]``: the frame (a file holding one data frame, as published)
decoded by ``mocapd.protocol.decode``, printed as JSON (float32 values as the exact
float64 of each; 64-bit integers as strings); with a skeleton frame, also the world
positions ``forward_kinematics`` rebuilds from the posture's bones.
``set-bones CONTROL AGENT``: switch the bones field on for AGENT (control op set_bones),
retrying until the daemon knows the agent (at most 60 s).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from mocapd.protocol import ControlClient, ControlError, decode, forward_kinematics


def _plain(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return [float(x) if value.dtype.kind == "f" else int(x) for x in value.reshape(-1)]
    if isinstance(value, bool) or value is None or isinstance(value, str | float):
        return value
    if isinstance(value, int):
        return str(value)
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if hasattr(value, "__dataclass_fields__"):
        return {k: _plain(getattr(value, k)) for k in value.__dataclass_fields__}
    return repr(value)


def decode_command(frame: Path, skeleton: Path | None) -> dict[str, Any]:
    decoded = decode(frame.read_bytes())
    out = {"topic": decoded.topic, "kind": decoded.kind, "message": _plain(decoded.message)}
    if skeleton is not None:
        sk = decode(skeleton.read_bytes()).message
        out["forward_kinematics"] = _plain(forward_kinematics(sk, decoded.message))
    return out


def set_bones(control: str, agent: str) -> dict[str, Any]:
    deadline = time.monotonic() + 60.0
    with ControlClient(control, timeout=5.0) as client:
        while True:
            try:
                return client.set_bones(agent, enabled=True)
            except (ControlError, TimeoutError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)


def main(argv: list[str]) -> int:
    if len(argv) >= 2 and argv[0] == "decode":
        skeleton = Path(argv[2]) if len(argv) > 2 else None
        print(json.dumps(decode_command(Path(argv[1]), skeleton)))
        return 0
    if len(argv) == 3 and argv[0] == "set-bones":
        print(json.dumps(_plain(set_bones(argv[1], argv[2]))))
        return 0
    print("usage: python_helper.py decode FRAME [SKELETON] | set-bones CONTROL AGENT",
          file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
