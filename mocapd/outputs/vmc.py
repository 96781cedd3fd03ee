"""The VMC protocol (Virtual Motion Capture, OSC over UDP): the performer in VTuber tools.

One OSC bundle per posture (``docs/outputs.md``), its messages laid out by python-osc:

- ``/VMC/Ext/OK`` (int loaded = 1, int calibration state = 3 calibrated, int
  calibration mode = 0 normal, int tracking status = 1 ok);
- ``/VMC/Ext/T`` (float) the agent's time in seconds;
- ``/VMC/Ext/Root/Pos`` ``"root"`` at the origin, unrotated (the hips carry the place);
- ``/VMC/Ext/Bone/Pos`` (str name, float p.x p.y p.z, float q.x q.y q.z q.w) per bone of
  the rig map (default ``unity``: Unity Humanoid bone names), local to the parent bone,
  in Unity's left-handed frame: x negated, quaternion (x, -y, -z, w).

The socket is non-blocking and connected, so a receiver that is gone shows as a
refused send (counted in ``errors``) and never as a wait of the loop.
"""

from __future__ import annotations

import logging
import socket
import struct
from typing import Any, ClassVar

import numpy as np
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder

from mocapd.io.bvh import BvhError
from mocapd.io.retarget import Retargeter, load_rig_map
from mocapd.loopback import is_loopback_host
from mocapd.outputs.base import Output, OutputError
from mocapd.rotations import matrix_to_quat

log = logging.getLogger(__name__)

DEFAULT_PORT = 39539  #: the VMC protocol's usual receiver port (VSeeFace, EVMC4U...)
_KEYS = frozenset({"host", "port", "map", "allow_remote"})
#: Unity's frame is ours mirrored in x (right-handed Y up -> left-handed Y up)
_MIRROR = np.array([-1.0, 1.0, 1.0])


def to_unity(positions: np.ndarray, rotations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (..., 3) and rotation matrices (..., 3, 3) in mocapd's frame as Unity
    positions (..., 3) and quaternions (..., 4) in Unity's order x, y, z, w."""
    q = matrix_to_quat(rotations)  # w, x, y, z
    unity_q = np.stack([q[..., 1], -q[..., 2], -q[..., 3], q[..., 0]], axis=-1)
    return positions * _MIRROR, unity_q


def _message(address: str, *args: Any) -> Any:
    builder = OscMessageBuilder(address=address)
    for value in args:
        builder.add_arg(value)
    return builder.build()


class VmcOutput(Output):
    """``[[outputs]] kind = "vmc"``: host, port, map (rig map name or TOML path),
    allow_remote (needed for a host that is not loopback)."""

    kind: ClassVar[str] = "vmc"

    @classmethod
    def check_settings(cls, settings: dict[str, Any], skeleton: Any) -> dict[str, Any]:
        unknown = sorted(set(settings) - _KEYS - cls.COMMON_KEYS)
        if unknown:
            raise OutputError(unknown[0], f"unknown vmc output key (known: "
                                          f"{', '.join(sorted(_KEYS))})")
        out = {"host": settings.get("host", "127.0.0.1"),
               "port": settings.get("port", DEFAULT_PORT),
               "map": settings.get("map", "unity"),
               "allow_remote": settings.get("allow_remote", False)}
        if not isinstance(out["host"], str) or not out["host"]:
            raise OutputError("host", "must be a host name or an IP address")
        port = out["port"]
        if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
            raise OutputError("port", f"must be a UDP port (1 to 65535), not {port!r}")
        if not isinstance(out["allow_remote"], bool):
            raise OutputError("allow_remote", "must be true or false")
        if not is_loopback_host(out["host"]) and not out["allow_remote"]:
            raise OutputError("host", f"{out['host']!r} is not a loopback address: sending "
                                      "postures off this machine needs allow_remote = true")
        if not isinstance(out["map"], str) or not out["map"]:
            raise OutputError("map", "must be a rig map name or a .toml path")
        try:
            Retargeter(skeleton, load_rig_map(out["map"]))
        except BvhError as exc:
            raise OutputError("map", str(exc)) from None
        return out

    def __init__(self, agent: str, settings: dict[str, Any], skeleton: Any) -> None:
        super().__init__(agent, settings, skeleton)
        self.retargeter = Retargeter(skeleton, load_rig_map(settings["map"]))
        self.address = (settings["host"], int(settings["port"]))
        self.bundles = 0
        self._sock: socket.socket | None = None
        self._names = list(self.retargeter.names)
        self._parents = self.retargeter.parents
        self._has_parent = self._parents >= 0
        self._templates()

    def open(self) -> None:
        info = socket.getaddrinfo(*self.address, type=socket.SOCK_DGRAM)[0]
        sock = socket.socket(info[0], socket.SOCK_DGRAM)
        sock.setblocking(False)
        sock.connect(info[4])  # a connected socket hears the receiver's "port unreachable"
        self._sock = sock

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def frame(self, node_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unity-frame local positions (T, 3) and quaternions (T, 4) x,y,z,w of one
        posture's bones (the root's: its world placement)."""
        rt = self.retargeter
        rotations, positions = rt.solve(node_world[rt.layout.nodes])
        rotations, positions = rotations[0], positions[0]
        local_rot = rt.locals(rotations[None])[0]
        local_pos = positions.copy()
        parents = self._parents[self._has_parent]
        local_pos[self._has_parent] = np.einsum(
            "tji,tj->ti", rotations[parents], positions[self._has_parent] - positions[parents])
        return to_unity(local_pos, local_rot)

    def _templates(self) -> None:
        """The constant parts of a bundle, built once with python-osc: its header, the
        fixed messages, and per bone its ``/VMC/Ext/Bone/Pos`` message up to the seven
        float32 arguments (python-osc's builder costs some 80 us a message, 4 ms a
        posture; splicing the floats into these costs 50 us)."""
        empty = OscBundleBuilder(IMMEDIATELY).build().dgram  # "#bundle\0" + time tag
        ok = _message("/VMC/Ext/OK", 1, 3, 0, 1).dgram
        root = _message("/VMC/Ext/Root/Pos", "root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0).dgram
        self._head = empty + struct.pack(">i", len(ok)) + ok
        self._root = struct.pack(">i", len(root)) + root
        time_msg = _message("/VMC/Ext/T", 0.0).dgram
        self._time_prefix = struct.pack(">i", len(time_msg)) + time_msg[:-4]
        self._bone_prefixes = []
        for name in self._names:
            dgram = _message("/VMC/Ext/Bone/Pos", name, *([0.0] * 7)).dgram
            self._bone_prefixes.append(struct.pack(">i", len(dgram)) + dgram[:-28])

    def bundle(self, node_world: np.ndarray, time_s: float) -> bytes:
        """The OSC bundle of one posture."""
        positions, quats = self.frame(node_world)
        floats = np.concatenate([positions, quats], axis=1).astype(">f4").tobytes()
        parts = [self._head, self._time_prefix, struct.pack(">f", time_s), self._root]
        for i, prefix in enumerate(self._bone_prefixes):
            parts += (prefix, floats[28 * i:28 * i + 28])
        return b"".join(parts)

    def posture(self, node_world: np.ndarray, time_s: float) -> None:
        if self._sock is None:
            return
        data = self.bundle(node_world, time_s)
        try:
            self._sock.send(data)
        except OSError as exc:  # refused (receiver gone), buffer full, network down
            self.errors += 1
            if self.errors == 1 or self.errors % 1000 == 0:
                log.warning("vmc output of %s to %s:%d: %s (%d failed sends)", self.agent,
                            *self.address, exc, self.errors)
            return
        self.sent += 1

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "host": self.address[0], "port": self.address[1],
                "map": self.settings["map"]}
