"""``PostureEncoder.encode_live``'s template (the last frame's shape packed in one struct
call), ``quat_of_floats`` in comparisons and ``Publisher.posture`` give what their frozen
copies (``reference_encoder_live_template``) give.

Over long runs shaped like a daemon's (the same agent, DOF and node counts, actions and
stamps frame after frame, with the weights, stamps and ``seq`` moving) broken by every
change the template must notice: actions started, stopped, renamed or of other types,
weights out of range, of another type, 0.0 and -0.0, stamps missing, small, past
2**64 or of another int type, ``seq`` crossing each msgpack width, skeleton versions,
DOF and joints of other counts, dtypes and layouts, NaN and values past float32, Global
Motion matrices degenerate, scaled or non-finite: the same frames (every one kept), the
same fast and general counts, and most of the daemon-like frames from the template.
"""

from __future__ import annotations

import math
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import reference_encoder_live_template as reference
from test_publisher_posture import _Clock, _gm, _rotation, _Socket

import mocapd.daemon.publisher as publisher_module
from mocapd.daemon.publisher import PostureRecording, Publisher
from mocapd.protocol.posture_encoder import PostureEncoder
from mocapd.protocol.schema import ActionInfo, Stamps
from mocapd.rotations import quat_of_floats

_NAMES = ("live", "breathing", "idle", "nod")
_KINDS = ("live-mocap", "breathing", "idle", "nod")
_STATES = ("active", "starting", "stopping")


def _matrix(rng: np.random.Generator, i: int) -> np.ndarray:
    kind = i % 12
    if kind < 4:
        return _rotation(rng)
    if kind == 4:  # ties between the candidates: signs on the diagonal, a half turn
        return np.diag(rng.choice([-1.0, 1.0], 3))
    if kind == 5:
        return _rotation(rng) * rng.choice([1e-7, 1e-5, 0.5, 1.01, 1e100, 1e160])
    if kind == 6:
        m = _rotation(rng)
        m.flat[int(rng.integers(9))] = rng.choice([np.nan, np.inf, -np.inf, 1e308])
        return m
    if kind == 7:
        return np.zeros((3, 3)) if i % 2 else np.full((3, 3), -1 / 3)
    if kind == 8:
        return rng.normal(size=(3, 3)) * rng.choice([1e-13, 1e-6, 1.0, 1e3])
    if kind == 9:
        return _rotation(rng) + rng.normal(0, 1e-4, (3, 3))
    if kind == 10:
        return rng.integers(-1, 2, (3, 3)).astype(float)
    return np.round(_rotation(rng), int(rng.integers(1, 4)))


def test_quat_of_floats_gives_the_frozen_copy_s_quaternions() -> None:
    rng = np.random.default_rng(7)
    for i in range(20000):
        m = _matrix(rng, i).reshape(-1).tolist()
        with np.errstate(all="ignore"):
            new, old = quat_of_floats(*m), reference.quat_of_floats(*m)
        assert (new is None) == (old is None), (i, m)
        if new is not None:  # the same floats to the bit (sign of zero included)
            assert [math.copysign(1, v) for v in new] == [math.copysign(1, v) for v in old]
            assert new == old, (i, m)


class _Daemon:
    """Postures of one agent as a daemon publishes them, with damage now and then."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.n_dof, self.n_nodes = 128, 142
        self.actions = [("live", "live-mocap", "active")]
        self.version = 1
        self.seq = 0
        self.now = 67_000_000_000_000

    def _change(self) -> None:
        rng = self.rng
        kind = int(rng.integers(8))
        if kind == 0:
            self.n_dof, self.n_nodes = [(128, 142), (7, None), (40, 14), (0, 1)][
                int(rng.integers(4))]
        elif kind == 1:
            k = int(rng.integers(0, 4))
            self.actions = [(_NAMES[j], _KINDS[j], _STATES[int(rng.integers(3))])
                            for j in rng.permutation(4)[:k]]
        elif kind == 2:
            self.version = int(rng.choice([1, 2, 200, 70000]))
        elif kind == 3:  # just below a wider seq
            self.seq = int(rng.choice([125, 253, 65533, 2**32 - 3, 2**64 - 3]))
        elif kind == 4:
            self.now = int(rng.choice([67_000_000_000_000, 2**32 - 2, 2**64 - 5]))

    def posture(self, i: int) -> tuple[Any, ...]:
        rng = self.rng
        if rng.random() < 0.03:
            self._change()
        self.seq = self.seq + 1 if self.seq < 2**64 - 1 else 0
        self.now += 15_625_000
        dof: Any = rng.uniform(-3, 3, self.n_dof)
        joints: Any = None if self.n_nodes is None else rng.uniform(-2, 2, (self.n_nodes, 3))
        gm = np.eye(4)
        gm[:3, :3] = _rotation(rng)
        gm[:3, 3] = rng.uniform(-3, 3, 3)
        weights = [1.0 if rng.random() < 0.7 else float(rng.uniform(0, 1))
                   for _ in self.actions]
        actions: Any = [ActionInfo(name, kind, state, w)
                        for (name, kind, state), w in zip(self.actions, weights, strict=True)]
        now = self.now
        stamps = Stamps(now - 9000, now - 6000, now - 5000, now - 3000, now - 1000, now,
                        now + 1_700_000_000_000_000_000)
        version: Any = self.version
        seq: Any = self.seq
        if rng.random() < 0.25:
            damage = int(rng.integers(20))
            if damage == 0 and actions:
                actions[0].weight = float(rng.choice([0.0, -0.0, 1.5, -0.1, np.nan]))
            elif damage == 1 and actions:
                actions[0].weight = 1
            elif damage == 2 and actions:  # equal names of other objects: the template's
                a = actions[-1]
                actions[-1] = ActionInfo("".join(a.name), "".join(a.kind), a.state, a.weight)
            elif damage == 3 and actions:
                actions[0].name = "other"
            elif damage == 4:
                actions = tuple(actions)
            elif damage == 5:
                stamps.sample_ns = stamps.receive_ns = stamps.solve_ns = None
            elif damage == 6:
                stamps.decode_ns = int(rng.choice([5, 200, 70000, 2**32 - 1, 2**32]))
            elif damage == 7:
                stamps.blend_ns = 2**64 + int(rng.integers(3))
            elif damage == 8:
                stamps.solve_ns = np.int64(now % 2**62)
            elif damage == 9:
                stamps.publish_ns = True
            elif damage == 10 and dof.size:
                dof[int(rng.integers(dof.size))] = rng.choice(
                    [np.nan, np.inf, 1e19, 3.4028235e38, 1e39, 1e200])
            elif damage == 11 and joints is not None:
                joints[int(rng.integers(joints.shape[0])), int(rng.integers(3))] = rng.choice(
                    [np.nan, -np.inf, 1e38, 1e39])
            elif damage == 12:
                dof = dof.astype(np.float32)
            elif damage == 13 and joints is not None:
                joints = np.asfortranarray(joints) if i % 2 else joints.astype(np.float32)
            elif damage == 14:
                dof = np.repeat(dof, 2)[::2]
            elif damage == 15:
                gm[:3, :3] = _matrix(rng, i)
            elif damage == 16:
                gm[int(rng.integers(3)), 3] = rng.choice([1e39, np.nan, 3.4028235e38, 1e308])
            elif damage == 17:
                gm = gm.astype(np.float32) if i % 2 else _gm(rng, i)
            elif damage == 18:
                version = [-1, 2**64, 1.0, True][i % 4]
            else:
                seq = [-1, 2**64, np.int64(5), float(seq)][i % 4]
        return seq, version, dof, gm, joints, actions, stamps


def test_template_frames_are_those_of_the_frozen_copy() -> None:
    new, old = PostureEncoder("alice"), PostureEncoder("alice")
    old_encode = types.MethodType(reference.encode_live, old)
    learned = 0
    learn = new._encode_live_and_learn

    def counting(*args: Any) -> Any:
        nonlocal learned
        learned += 1
        return learn(*args)

    new._encode_live_and_learn = counting  # type: ignore[method-assign]
    daemon = _Daemon(2026)
    frames_new, frames_old = [], []
    n = 12000
    for i in range(n):
        parts = daemon.posture(i)
        outcomes = []
        for encode, frames in ((new.encode_live, frames_new), (old_encode, frames_old)):
            try:
                frame = encode(*parts)
            except Exception as exc:  # whatever it is, both must raise the same
                frame = (type(exc).__name__, str(exc))
            outcomes.append(frame)
            frames.append(frame)
        assert outcomes[0] == outcomes[1], (i, parts)
    assert frames_new == frames_old  # (no frame changed when a later one reused a buffer)
    assert (new.fast, new.general) == (old.fast, old.general)
    assert new.fast > n // 2
    assert n - learned > n // 2, "most frames from the template"


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning",
                            "ignore:invalid value encountered:RuntimeWarning")  # matrix_to_quat
@pytest.mark.parametrize("refuse", [0, 5])
def test_publisher_postures_are_those_of_the_frozen_copy(monkeypatch, tmp_path: Path,
                                                         refuse: int) -> None:
    clock = _Clock()
    monkeypatch.setattr(publisher_module, "time", clock)
    monkeypatch.setattr(reference, "time", clock)
    new, old = Publisher(_Socket(refuse)), Publisher(_Socket(refuse))
    old.posture = types.MethodType(reference.posture, old)  # type: ignore[method-assign]
    for pub, name in ((new, "new"), (old, "old")):
        pub.recordings["alice"] = [PostureRecording(tmp_path / f"{name}.rec", "alice", {})]
    daemon = _Daemon(11)
    for i in range(4000):
        _seq, version, dof, gm, joints, actions, stamps = daemon.posture(i)
        agent = "alice" if i % 13 else "bob"
        clock.now = daemon.now
        if i == 2500:  # a recording stopped
            for pub in (new, old):
                pub.recordings.pop("alice").pop().close()
        outcomes = []
        for pub in (new, old):
            kept = Stamps(*(getattr(stamps, f) for f in stamps.__slots__))
            try:
                sent = pub.posture(agent, version if type(version) is int else 1, dof, gm,
                                   joints, actions, kept)
            except Exception as exc:  # whatever it is, both must raise the same
                sent = (type(exc).__name__, str(exc))
            outcomes.append((sent, kept))
        assert outcomes[0] == outcomes[1], i
        assert new.socket.frames == old.socket.frames, i
    for pub in (new, old):
        pub.close()
    assert (tmp_path / "new.rec").read_bytes() == (tmp_path / "old.rec").read_bytes()
    for counter in ("published", "_seq", "dropped", "encode_errors"):
        assert getattr(new, counter) == getattr(old, counter)
    for agent, encoder in new._posture_encoders.items():
        former = old._posture_encoders[agent]
        assert (encoder.fast, encoder.general) == (former.fast, former.general)
    assert new.published["posture"] > 2000
