"""The Subscriber's receive path gives what its frozen former copy gave, exactly.

``_accept`` (one Message construction, the skeleton look-up inline) against the frozen
copy over postures of every layout, stale and inconsistent skeletons, a control client
that answers, fails or is absent, sensors, status, skeleton and damaged frames: the same
messages (field values, types and arrays bit for bit), the same counters and skeleton
cache. And through real sockets, the single-socket blocking receive (a receive timeout
instead of a poll) and the multi-socket poll: the same messages, ``None`` on timeouts,
whatever timeouts follow one another.
"""

from __future__ import annotations

import dataclasses
import itertools
import time
import types
from typing import Any

import numpy as np
import pytest
import reference_subscriber_receive as reference
import reference_subscriber_recv
import zmq
from support import wait_until
from test_posture_decoder import _describe

from mocapd.protocol import Subscriber, codec
from mocapd.protocol.control import ControlError, ErrorCode
from mocapd.protocol.posture_encoder import PostureEncoder, SensorsEncoder
from mocapd.protocol.schema import (
    ActionInfo,
    DaemonStatus,
    PostureMessage,
    SensorsMessage,
    Stamps,
    StatusMessage,
)
from mocapd.protocol.skeleton_message import JointInfo, SkeletonMessage


def _message(msg: Any) -> Any:
    """A received Message but its reception times (each subscriber takes its own)."""
    if msg is None:
        return None
    return tuple((f.name, _describe(getattr(msg, f.name))) for f in dataclasses.fields(msg)
                 if f.name not in ("received_ns", "age_ns", "wall_age_ns")) + (
        ("age_ns", msg.age_ns is None), ("wall_age_ns", msg.wall_age_ns is None),
        ("gm", _describe(msg.gm)))


def _skeleton(version: int, n_dof: int = 2, agent: str = "alice") -> SkeletonMessage:
    return SkeletonMessage(
        agent=agent, seq=version, skeleton_version=version, skeleton_name="arm",
        node_names=["gm", "shoulder", "elbow", "hand"], parents=np.array([-1, 0, 1, 2]),
        node_types=np.array([2, 1, 1, 0]), node_dof=np.array([-1, 0, 1, -1]),
        offsets=np.tile(np.eye(4), (4, 1, 1)), gm_node=0,
        dof_names=[f"dof{i}" for i in range(n_dof)], dof_nodes=np.arange(n_dof) % 2 + 1,
        dof_axes=np.tile([1.0, 0, 0], (n_dof, 1)), dof_limits=np.tile([-1.0, 3], (n_dof, 1)),
        rest_dof=np.zeros(n_dof), joints=[JointInfo("elbow", np.array([1]), 2, "L_ARM")],
        body_parts={"L_ARM": np.array([1])}, segments={"forearm": 2},
    )


def _posture(rng: np.random.Generator, seq: int, *, n_dof: int = 2, version: int = 1,
             joints: bool = False, actions: int = 1, stamps: str = "all",
             agent: str = "alice") -> PostureMessage:
    q = rng.normal(size=4)
    now = time.monotonic_ns()
    stamp_values = {"all": dict(sample_ns=now - 900, receive_ns=now - 800, decode_ns=now - 700,
                                solve_ns=now - 600, blend_ns=now - 500, publish_ns=now,
                                publish_wall_ns=time.time_ns()),
                    "publish": dict(publish_ns=now), "wall": dict(publish_wall_ns=now),
                    "none": {}}[stamps]
    return PostureMessage(
        agent=agent, seq=seq, skeleton_version=version, dof=rng.uniform(-3, 3, n_dof),
        gm_position=rng.uniform(-2, 2, 3), gm_quaternion=q / np.linalg.norm(q),
        joints=rng.uniform(-2, 2, (5, 3)) if joints else None,
        actions=[ActionInfo(f"a{i}", "nod", "active", float(rng.uniform(0, 1)))
                 for i in range(actions)],
        stamps=Stamps(**stamp_values))


def _frames(rng: np.random.Generator) -> list[bytes]:
    """Postures (layouts, gaps, a restart, stale and inconsistent skeleton versions), the
    skeletons, sensors, status and damaged frames, interleaved."""
    alice, bob = PostureEncoder("alice"), PostureEncoder("bob")
    sensors = SensorsEncoder("flock")
    frames = [alice.encode(_posture(rng, 0))]  # no skeleton yet
    frames.append(codec.encode(_skeleton(1)))
    seq = 0
    for i in range(240):
        seq = 3 if i == 150 else seq + 1 + (i % 41 == 0) * 2
        version = 1 if i < 60 else 2 if i < 120 else 3
        n_dof = 3 if 100 <= i < 110 else 2  # version 2's skeleton has 3 DOF, from i 90
        frame = alice.encode(_posture(rng, seq, n_dof=n_dof, version=version,
                                      joints=i % 30 < 15, actions=i // 40 % 3,
                                      stamps=("all", "publish", "wall", "none")[i // 20 % 4]))
        frames.append(frame)
        if i == 90:
            frames.append(codec.encode(_skeleton(2, n_dof=3)))
        if i % 7 == 0:
            frames.append(bob.encode(_posture(rng, i, agent="bob")))
        if i % 11 == 0:
            frames.append(frame[:int(rng.integers(len(frame)))])
            spoiled = bytearray(frame)
            spoiled[int(rng.integers(20, len(frame)))] ^= 0xFF
            frames.append(bytes(spoiled))
        if i % 13 == 0:
            q = rng.normal(size=(4, 4))
            frames.append(sensors.encode(SensorsMessage(
                device="flock", seq=i, orientations=q / np.linalg.norm(q, axis=1,
                                                                      keepdims=True),
                valid=np.ones(4, bool), positions=None, device_time=None,
                stamps=Stamps(publish_ns=time.monotonic_ns()))))
        if i % 17 == 0:
            frames.append(codec.encode(StatusMessage(
                seq=i, devices=[], agents=[], daemon=DaemonStatus(1.0, 64.0))))
    frames += [b"", b"posture.alice\0", b"nonsense\0\x80", b"posture.alice\0\xc1"]
    return frames


class _Control:
    """A control client: the skeleton of each version (2 fails once, 3 times out)."""

    def __init__(self) -> None:
        self.calls = 0

    def get_skeleton(self, agent: str) -> SkeletonMessage:
        self.calls += 1
        if self.calls == 1:
            raise ControlError(ErrorCode.NOT_FOUND, "not yet")
        if self.calls == 3:
            raise TimeoutError("no answer")
        return _skeleton(2, n_dof=3) if self.calls < 6 else _skeleton(3)


def _pair(**kwargs: Any) -> tuple[Subscriber, Subscriber]:
    new = Subscriber("tcp://127.0.0.1:1", topics=("posture", "skeleton", "sensors", "status"),
                     **kwargs)
    old = Subscriber("tcp://127.0.0.1:1", topics=("posture", "skeleton", "sensors", "status"),
                     **{k: (_Control() if k == "control" else v) for k, v in kwargs.items()})
    old._accept = types.MethodType(reference._accept, old)
    return new, old


def _same_counters(new: Subscriber, old: Subscriber) -> None:
    for counter in ("received", "gaps", "restarts", "errors"):
        assert getattr(new, counter) == getattr(old, counter), counter
    assert _describe(new.skeletons) == _describe(old.skeletons)


@pytest.mark.parametrize("options", [{}, {"dtype": np.float32}, {"control": "client"}])
def test_accept_gives_the_messages_and_counters_of_the_frozen_copy(options):
    rng = np.random.default_rng(23)
    frames = _frames(rng)
    if "control" in options:
        options = {"control": _Control()}
    new, old = _pair(**options)
    try:
        kept = 0
        for frame in frames:
            mine, theirs = new._accept(frame), old._accept(frame)
            assert _message(mine) == _message(theirs)
            kept += mine is not None
        _same_counters(new, old)
        assert kept > 200 and new.errors["n_dof"] > 0 and sum(new.errors.values()) > 40
        assert new.gaps["posture.alice"] > 0 and new.restarts["posture.alice"] >= 1
        assert new.decoder.fast > 150
    finally:
        new.close()
        old.close()


@pytest.fixture
def ctx():
    context = zmq.Context()
    yield context
    context.destroy(linger=0)


def _receive_all(sub: Subscriber, until: str, timeout: float, rest: float) -> list[Any]:
    """Messages until the posture of agent ``until`` (a marker) is received, then those
    that follow within ``rest`` seconds (latest-only: no order between sockets)."""
    got: list[Any] = []
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        msg = sub.recv(timeout)
        if msg is not None:
            got.append(msg)
            if msg.name == until:
                while (msg := sub.recv(rest)) is not None:
                    got.append(msg)
                return got
    raise AssertionError("the marker never arrived")


@pytest.mark.parametrize("conflate", [False, True])
def test_sockets_give_what_the_frozen_receive_gave(ctx, conflate):
    """Single socket (keep-all: a blocking receive with a timeout) and three sockets
    (latest-only postures of two agents, skeletons apart: the poll), with timeouts of
    every kind between the frames, bad frames among them."""
    pub = ctx.socket(zmq.PUB)
    pub.linger = 0
    pub.sndhwm = 100_000
    endpoint = f"tcp://127.0.0.1:{pub.bind_to_random_port('tcp://127.0.0.1')}"
    kwargs: dict[str, Any] = dict(agents=["alice", "probe"], context=ctx)
    if conflate:
        kwargs.update(conflate=True, topics=("posture", "skeleton"))
    else:
        kwargs.update(keep_all=True, topics=("posture", "skeleton", "sensors"))
    new, old = Subscriber(endpoint, **kwargs), Subscriber(endpoint, **kwargs)
    for name in ("recv_frame", "recv", "_accept"):
        setattr(old, name, types.MethodType(getattr(reference, name), old))
    assert (len(new._sockets) == 1) is (not conflate)
    rng = np.random.default_rng(5)
    probe = PostureEncoder("probe")
    try:
        def connected() -> bool:
            pub.send(probe.encode(_posture(rng, 0, agent="probe")))
            return all(s.recv(0.01) is not None for s in (new, old))

        assert wait_until(connected, timeout=30), "both subscribers connected"
        pub.send(probe.encode(_posture(rng, 999, agent="probe")))  # after every probe
        for sub in (new, old):
            deadline = time.monotonic() + 60
            while (msg := sub.recv(1.0)) is None or msg.seq != 999:
                assert time.monotonic() < deadline, "the last probe arrived"
            assert sub.recv(0) is None and sub.recv(0.02) is None
            for counter in (sub.received, sub.gaps, sub.restarts, sub._last_seq):
                counter.clear()  # (the probes until connected: as many as it took each)
        frames = _frames(rng)
        for round_, timeout in enumerate((None, 0.5, 0.001, 2.0)):
            batch = frames[round_::4] if not conflate else frames[round_ * 30:round_ * 30 + 1]
            for frame in batch:
                pub.send(frame)
            pub.send(probe.encode(_posture(rng, round_ + 1, agent="probe")))
            wait = 5.0 if timeout is None or timeout < 0.1 else timeout
            rest = 1.0 if conflate else 0.0
            mine = [_message(m) for m in _receive_all(new, "probe", wait, rest)]
            theirs = [_message(m) for m in _receive_all(old, "probe", wait, rest)]
            if conflate:
                mine, theirs = sorted(mine, key=repr), sorted(theirs, key=repr)
            assert mine == theirs
            if timeout is None:  # a blocking receive of what is there
                pub.send(probe.encode(_posture(rng, 100, agent="probe")))
                assert new.recv(None).seq == 100 and old.recv(None).seq == 100
            for sub in (new, old):
                assert sub.recv(0) is None
                assert sub.recv_frame(0.01) is None
        _same_counters(new, old)
        assert new.received["posture.probe"] >= 5
    finally:
        new.close()
        old.close()
        pub.close(linger=0)
    with pytest.raises(RuntimeError):
        new.recv_frame(0)


class _FakeSocket:
    """A single socket's ``recv``, ``poll`` and ``rcvtimeo``: the frames in turn, ``zmq.Again`` for
    each None among them (a receive timeout); the receive timeouts set, in order."""

    def __init__(self, frames: list[bytes | None]) -> None:
        self.frames = list(frames)
        self.timeouts: list[int] = []

    @property
    def rcvtimeo(self) -> int:
        return self.timeouts[-1] if self.timeouts else -1

    @rcvtimeo.setter
    def rcvtimeo(self, value: int) -> None:
        self.timeouts.append(value)

    def recv(self, copy: bool = True) -> bytes:
        frame = self.frames.pop(0) if self.frames else None
        if frame is None:
            raise zmq.Again()
        return frame

    def poll(self, timeout: int | None = None, flags: int = zmq.POLLIN) -> int:
        """``zmq.POLLIN`` if a frame is next (not a receive timeout), else 0."""
        return zmq.POLLIN if self.frames and self.frames[0] is not None else 0


@pytest.mark.parametrize("options", [{}, {"dtype": np.float32}, {"control": "client"}])
def test_the_one_socket_receive_gives_what_the_frozen_recv_gave(monkeypatch, options):
    """``recv`` with its one-socket receive and its usual posture written out against the
    frozen ``recv``, ``recv_frame`` and ``_accept``: the same messages, None on timeouts,
    the same receive timeouts set (a clock that moves a step a reading: the same remaining
    times), the same counters and skeleton cache."""
    rng = np.random.default_rng(41)
    frames: list[bytes | None] = []
    for i, frame in enumerate(_frames(rng)):
        frames.append(frame)
        if i % 9 == 0:
            frames.append(None)
    clock = [0]

    def monotonic() -> float:  # from 0 at each receive (each subscriber reads the same)
        clock[0] += 1
        return clock[0] * 0.0004

    monkeypatch.setattr(time, "monotonic", monotonic)
    if "control" in options:
        options = {"control": _Control()}
    # (no warm-up: its clock readings would move this virtual clock; its own tests)
    new, old = _pair(warm_up=False, **options)
    for name in ("recv_frame", "recv"):
        setattr(old, name, types.MethodType(getattr(reference_subscriber_recv, name), old))
    real = [new._single, old._single]
    new._single, old._single = _FakeSocket(frames), _FakeSocket(frames)
    try:
        timeouts = itertools.cycle((None, 0.5, 0.001, 0, -1.0, 2.0, 0.0015))
        got = 0
        while new._single.frames or old._single.frames:
            timeout = next(timeouts)
            clock[0] = 0
            mine = new.recv(timeout)
            clock[0] = 0
            theirs = old.recv(timeout)
            assert _message(mine) == _message(theirs)
            got += mine is not None
        assert new._single.timeouts == old._single.timeouts
        assert len(set(new._single.timeouts)) > 3
        _same_counters(new, old)
        assert got > 200 and new.decoder.fast > 150 and new.errors["n_dof"] > 0
        assert new.gaps["posture.alice"] > 0 and new.restarts["posture.alice"] >= 1
    finally:
        new._single, old._single = real
        new.close()
        old.close()
    for sub in (new, old):
        with pytest.raises(RuntimeError):
            sub.recv(0)
