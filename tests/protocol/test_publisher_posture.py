"""``Publisher.posture`` sends what its frozen former copy sent, byte for byte.

The usual posture now goes straight to its frame (``PostureEncoder.encode_live``: the
Global Motion matrix read once, no message, no position or quaternion arrays); every
other goes the former way. Over many random postures (DOF and joints of float64 and
float32, Global Motion matrices of every rotation, float32 ones, degenerate, non-finite,
of another shape, positions beyond float32; NaN, huge and wrong-typed arrays, bad action
weights, stamps of every width, bones and timecodes): the same frames, return values,
counters and recordings as the frozen copy, and the same encoder statistics wherever the
fast path's finite check (a sum of squares) is not near float32 overflow.
"""

from __future__ import annotations

import math
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import reference_publisher_posture as reference
import zmq

import mocapd.daemon.publisher as publisher_module
from mocapd.daemon.publisher import PostureRecording, Publisher
from mocapd.protocol.schema import ActionInfo, Stamps


class _Socket:
    """The sends of a Publisher; every ``refuse``-th one refused as a full queue."""

    def __init__(self, refuse: int = 0) -> None:
        self.frames: list[bytes] = []
        self.refuse = refuse

    def send(self, frame: bytes, flags: int = 0, copy: bool = True) -> None:
        if self.refuse and (len(self.frames) + 1) % self.refuse == 0:
            self.frames.append(b"refused")
            raise zmq.Again()
        self.frames.append(bytes(frame))

    def close(self, linger: int = 0) -> None:
        pass


class _Clock:
    """``time`` as the publisher reads it: one fixed reading per posture."""

    def __init__(self) -> None:
        self.now = 0

    def monotonic_ns(self) -> int:
        return self.now

    def time_ns(self) -> int:
        return self.now + 1_700_000_000_000_000_000


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _gm(rng: np.random.Generator, i: int) -> Any:
    gm = np.eye(4)
    kind = i % 23
    if kind < 12:
        gm[:3, :3] = _rotation(rng)
    elif kind == 12:
        gm[:3, :3] = np.diag([1.0, -1.0, -1.0])  # w = 0: another candidate
    elif kind == 13:
        gm[:3, :3] = np.diag([-1.0, 1.0, -1.0])
    elif kind == 14:
        gm[:3, :3] = 0.0  # degenerate
    elif kind == 15:
        gm[1, 1] = np.nan
    elif kind == 16:
        gm[:3, :3] = _rotation(rng) * 1.01  # a scaled rotation (its quaternion normalised)
    elif kind == 17:
        return (gm[:3] if i % 2 else gm).astype(np.float32)  # float32 (and a 3x4 one)
    elif kind == 18:
        gm[:3, :3] = _rotation(rng)
        return gm[:3]  # 3x4: the former way
    gm[:3, 3] = rng.uniform(-3, 3, 3)
    if kind == 19:
        gm[0, 3] = 1e39  # beyond float32
    elif kind == 20:
        gm[2, 3] = [np.inf, -np.inf, np.nan][i % 3]
    elif kind == 21:
        gm[1, 3] = 3.4028235e38 * (1 + (i % 2) * 1e-9)  # float32's largest, and just past
    elif kind == 22:
        gm[:3, :3] = _rotation(rng) + rng.normal(0, 1e-4, (3, 3))
    return gm


def _arrays(rng: np.random.Generator, i: int) -> tuple[Any, Any]:
    n_dof = (0, 1, 7, 40, 128)[i % 5]
    dof: Any = rng.uniform(-3, 3, n_dof)
    joints: Any = rng.uniform(-2, 2, (n_dof // 3 + 1, 3)) if i % 3 else None
    kind = i % 19
    if kind == 1 and n_dof:
        dof[i % n_dof] = [np.nan, np.inf, -np.inf][i % 3]
    elif kind == 2:
        dof = dof.astype(np.float32)
    elif kind == 3:
        dof = np.arange(n_dof)  # ints: the general encoder
    elif kind == 4 and joints is not None:
        joints[0, 1] = np.nan
    elif kind == 5 and n_dof:
        dof[0] = 1e39  # beyond float32
    elif kind == 6 and joints is not None:
        joints = joints.astype(np.float32).T.copy().T  # not C-contiguous
    elif kind == 7:
        dof = dof.reshape(1, -1)  # 2-D: refused
    elif kind == 8 and joints is not None:
        joints = joints[:, :2]
    elif kind == 9:
        dof = list(dof)
    elif kind == 10 and n_dof:
        dof[0] = 1e19 * (1 + i % 3)  # a sum of squares at float32's overflow
    return dof, joints


def _actions(rng: np.random.Generator, i: int) -> Any:
    actions = [ActionInfo(f"a{k}", "nod", "active", float(rng.uniform(0, 1)))
               for k in range(i % 4)]
    if i % 29 == 5 and actions:
        actions[0].weight = 1.5
    elif i % 29 == 6 and actions:
        actions[0].weight = 1  # an int
    elif i % 29 == 7:
        actions = tuple(actions)
    return actions


def _stamps(i: int) -> Stamps:
    values = [5, 127, 128, 65535, 2**32, 2**40, 2**63]
    if i % 5 == 0:
        return Stamps()
    if i % 5 == 1:
        return Stamps(sample_ns=values[i % 7], blend_ns=values[(i + 3) % 7])
    return Stamps(*(values[(i + k) % 7] for k in range(5)))


def _extras(rng: np.random.Generator, i: int) -> dict[str, Any]:
    if i % 31 == 3:
        q = rng.normal(size=(3, 4))
        return {"bones": (np.zeros(3), q / np.linalg.norm(q, axis=1, keepdims=True), None,
                          None)}
    if i % 31 == 4:
        return {"timecode": ("01:02:03:04", 3_000, "30")}
    return {}


@pytest.mark.parametrize("refuse", [0, 7])
def test_postures_give_the_frames_and_counters_of_the_frozen_copy(monkeypatch, tmp_path: Path,
                                                                   refuse):
    clock = _Clock()
    monkeypatch.setattr(publisher_module, "time", clock)
    monkeypatch.setattr(reference, "time", clock)
    new, old = Publisher(_Socket(refuse)), Publisher(_Socket(refuse))
    old.posture = types.MethodType(reference.posture, old)
    for pub, name in ((new, "new"), (old, "old")):
        pub.recordings["alice"] = [PostureRecording(tmp_path / f"{name}.rec", "alice", {})]
    rng = np.random.default_rng(11)
    near_overflow = 0
    for i in range(3000):
        dof, joints = _arrays(rng, i)
        gm = _gm(rng, i)
        actions, extras = _actions(rng, i), _extras(rng, i)
        agent = "alice" if i % 11 else "bob"
        clock.now = 10**15 + i * 15_625_000
        outcomes = []
        for pub in (new, old):
            stamps = _stamps(i)
            try:
                sent = pub.posture(agent, i % 300, dof, gm, joints, actions, stamps, **extras)
            except Exception as exc:  # whatever it is, both must raise the same
                sent = (type(exc).__name__, str(exc))
            outcomes.append((sent, stamps))
        assert outcomes[0] == outcomes[1], i
        assert new.socket.frames == old.socket.frames, i
        near_overflow += type(dof) is np.ndarray and dof.size and math.isfinite(
            float(np.max(np.abs(dof), initial=0))) and np.max(np.abs(dof)) > 1e18
    for pub in (new, old):
        pub.close()
    assert (tmp_path / "new.rec").read_bytes() == (tmp_path / "old.rec").read_bytes()
    for counter in ("published", "_seq"):
        assert getattr(new, counter) == getattr(old, counter)
    assert (new.dropped, new.encode_errors) == (old.dropped, old.encode_errors)
    assert new.encode_errors > 100 and sum(new.published.values()) > 1500
    for agent, encoder in new._posture_encoders.items():
        former = old._posture_encoders[agent]
        assert encoder.fast + encoder.general == former.fast + former.general
        assert abs(encoder.fast - former.fast) <= near_overflow
        assert encoder.fast > 1000 or agent == "bob"


def test_frames_go_through_a_socket_class_own_send():
    """A plain ZeroMQ socket is sent on below pyzmq's Python layer; a socket class with
    its own ``send`` gets every frame through it."""
    ctx = zmq.Context()
    seen: list[bytes] = []

    class Counting(zmq.Socket):
        def send(self, data: Any, flags: int = 0, copy: bool = True, **kwargs: Any) -> Any:
            seen.append(bytes(data))
            return super().send(data, flags, copy=copy, **kwargs)

    try:
        for sock, own in ((ctx.socket(zmq.PUB), False), (Counting(ctx, zmq.PUB), True)):
            sock.bind("tcp://127.0.0.1:*")
            pub = Publisher(sock)
            gm = np.eye(4)
            assert pub.posture("alice", 1, np.zeros(3), gm, None, [], Stamps())
            assert len(seen) == own and pub.published["posture"] == 1
            pub.close()
    finally:
        ctx.term()
