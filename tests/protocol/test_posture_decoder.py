"""The template decoder of posture frames gives the general decoder's outcome, exactly.

Over many random postures and layouts (DOF and node counts, actions, stamps present or
not, ints across msgpack's width boundaries), layouts switching frame to frame, frames
of other kinds, and damaged frames (cut short, bytes changed, NaN, a quaternion off unit
length, bad weights and ints, extra or missing keys): every frame decodes to the same
message (field values and types, arrays bit for bit with the same dtype, shape, strides
and flags) or is refused with the same ProtocolError as by the frozen copy of the
decoder the Subscriber ran before. The same for sensors frames. And through a real
PUB/SUB on loopback, a Subscriber with the template decoder receives what one with the
frozen decoder receives, with the same counters.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import struct
import time
from collections import Counter
from types import SimpleNamespace
from typing import Any

import msgpack
import numpy as np
import pytest
import zmq
from reference_subscriber_decode import decode as reference_decode
from support import wait_until

from mocapd.protocol import Subscriber, codec
from mocapd.protocol.posture_decoder import FrameDecoder
from mocapd.protocol.posture_encoder import PostureEncoder, SensorsEncoder
from mocapd.protocol.schema import (
    ActionInfo,
    DaemonStatus,
    PostureMessage,
    SensorsMessage,
    Stamps,
    StatusMessage,
)

#: ints on both sides of every msgpack uint width boundary
BOUNDARIES = [0, 1, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**32 + 1,
              2**63, 2**64 - 1]


def _describe(value: Any) -> Any:
    """Everything observable of a decoded value, types included."""
    if isinstance(value, np.ndarray):
        return ("ndarray", value.dtype.str, value.shape, value.strides, value.flags.writeable,
                value.flags.c_contiguous, value.flags.owndata, value.tobytes())
    if dataclasses.is_dataclass(value):
        return (type(value).__name__,
                tuple((f.name, _describe(getattr(value, f.name)))
                      for f in dataclasses.fields(value)))
    if isinstance(value, list | tuple):
        return (type(value).__name__, tuple(_describe(v) for v in value))
    if isinstance(value, dict):
        return ("dict", tuple((k, _describe(v)) for k, v in value.items()))
    if isinstance(value, float) and math.isnan(value):
        return ("float", "nan")
    return (type(value).__name__, value)


def _outcome(decode: Any, frame: Any) -> Any:
    try:
        d = decode(frame)
    except Exception as exc:  # whatever it is, both must raise the same
        return ("raised", type(exc).__name__, getattr(exc, "field", None), str(exc))
    return ("ok", d.topic, d.kind, d.name, _describe(d.message))


def _same(decoder: FrameDecoder, frame: Any) -> Any:
    expected = _outcome(reference_decode, frame)
    assert _outcome(decoder.decode, frame) == expected
    return expected


def _unit(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    q = rng.normal(size=4 if n is None else (n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


STAMP_KINDS = ("all", "some", "none", "small")


def _posture(rng: np.random.Generator, seq: int, *, n_dof: int = 40, joints: bool = False,
             stamps: str = "all", actions: int = 2, agent: str = "alice",
             version: int | None = None) -> PostureMessage:
    now = time.monotonic_ns()
    stamp_values = {
        "all": dict(sample_ns=now - 900, receive_ns=now - 800, decode_ns=now - 700,
                    solve_ns=now - 600, blend_ns=now - 500, publish_ns=now,
                    publish_wall_ns=time.time_ns()),
        "some": dict(blend_ns=now - 500, publish_ns=now, publish_wall_ns=time.time_ns()),
        "none": {},
        "small": dict(sample_ns=seq % 2**64, publish_ns=(seq * 7) % 2**64,
                      publish_wall_ns=2**32 if seq % 2 else 2**32 - 1),
    }[stamps]
    kinds = ["live_mocap", "breathing", "keyframes", "look_at", "walk"]
    return PostureMessage(
        agent=agent, seq=seq, skeleton_version=seq % 300 if version is None else version,
        dof=rng.uniform(-3, 3, n_dof), gm_position=rng.uniform(-2, 2, 3),
        gm_quaternion=_unit(rng),
        joints=rng.uniform(-2, 2, (n_dof // 3 + 1, 3)) if joints else None,
        actions=[ActionInfo(f"act{i}", kinds[i % len(kinds)], "active",
                            float(rng.choice([0.0, 1.0, rng.uniform(0, 1)])))
                 for i in range(actions)],
        stamps=Stamps(**stamp_values),
    )


LAYOUTS = list(itertools.product([0, 1, 40, 128], [False, True], [0, 1, 2, 15, 16],
                                 STAMP_KINDS))


@pytest.mark.parametrize(("n_dof", "joints", "actions", "stamps"), LAYOUTS)
def test_random_postures_of_every_layout_equal_the_general_decoder(n_dof, joints, actions,
                                                                   stamps):
    rng = np.random.default_rng(abs(hash((n_dof, joints, actions, stamps))) % 10_000)
    encoder, decoder = PostureEncoder("alice"), FrameDecoder()
    seqs = BOUNDARIES + [int(s) for s in rng.integers(0, 2**63, 12)]
    for seq, version in zip(seqs, itertools.cycle(BOUNDARIES[::-1]), strict=False):
        frame = encoder.encode(_posture(rng, seq, n_dof=n_dof, joints=joints, stamps=stamps,
                                        actions=actions, version=version))
        assert _same(decoder, frame)[0] == "ok"
    if stamps != "small":  # (the small stamps change width, hence layout, every frame)
        assert decoder.fast == len(seqs) - 1
        assert decoder.general == 1


def test_layouts_switching_every_frame_and_other_kinds_equal_the_general_decoder():
    rng = np.random.default_rng(5)
    decoder = FrameDecoder()
    encoders = {a: PostureEncoder(a) for a in ("alice", "bob")}
    sensors = SensorsEncoder("flock")
    for seq in range(600):
        agent = "alice" if rng.integers(3) else "bob"
        message = _posture(rng, seq, agent=agent, n_dof=int(rng.choice([1, 40, 128])),
                           joints=bool(rng.integers(2)),
                           stamps=STAMP_KINDS[int(rng.integers(3))],
                           actions=int(rng.choice([0, 1, 2])))
        if seq % 7 == 0:
            message.bones, message.bones_root = _unit(rng, 3), rng.uniform(-1, 1, 3)
        if seq % 11 == 0:
            message.timecode, message.frame, message.timecode_rate = "01:02:03:04", seq, "30"
        frames = [encoders[agent].encode(message)]
        if seq % 5 == 0:
            frames.append(sensors.encode(SensorsMessage(
                device="flock", seq=seq, orientations=_unit(rng, 4), valid=np.ones(4, bool),
                positions=rng.uniform(-1, 1, (4, 3)), device_time=seq / 64)))
        if seq % 13 == 0:
            frames.append(codec.encode(StatusMessage(
                seq=seq, devices=[], agents=[], daemon=DaemonStatus(1.0, 64.0))))
        for frame in frames:
            assert _same(decoder, frame)[0] == "ok"
    assert decoder.fast > 0  # (a layout repeated on the next frame of its agent)


def _payload(frame: bytes) -> tuple[bytes, dict]:
    topic, body = codec.split_frame(frame)
    return topic.encode() + b"\0", msgpack.unpackb(body, raw=False)


def _repack(prefix: bytes, payload: dict) -> bytes:
    return prefix + msgpack.packb(payload, use_bin_type=True)


def _f32(values: Any) -> bytes:
    return np.asarray(values, dtype="<f4").tobytes()


def _spoiled(frame: bytes) -> list[bytes]:
    """Frames of the same layout (the template's) with one value the schema refuses or
    that only the general decoder may accept, and frames of other layouts."""
    prefix, p = _payload(frame)
    n_dof = p["n_dof"]
    cases: list[dict] = []

    def case(**changes: Any) -> None:
        cases.append({**p, **changes})

    dof = np.frombuffer(p["dof"], "<f4").copy()
    for bad in (np.nan, np.inf, -np.inf, 3e38):
        if n_dof:
            spoilt = dof.copy()
            spoilt[n_dof // 2] = bad
            case(dof=spoilt.tobytes())
        case(gm_position=_f32([0.0, bad, 0.0]))
        if "joints" in p:
            joints = np.frombuffer(p["joints"], "<f4").copy()
            joints[-1] = bad
            case(joints=joints.tobytes())
    for q in ([1.0, 0, 0, 0.1], [0.0, 0, 0, 0], [np.nan, 0, 0, 0], [1.0005, 0, 0, 0],
              [0.9989, 0, 0, 0], [-1.0, 0, 0, 0]):
        case(gm_quaternion=_f32(q))
    if p["actions"]:
        for weight in (math.nan, math.inf, 1.5, -0.0, -1e-9, 1.0 + 1e-12, 0, 1, True, "1"):
            actions = [dict(a) for a in p["actions"]]
            actions[-1]["weight"] = weight
            case(actions=actions)
        case(actions=p["actions"][:-1])
        case(actions=[{**p["actions"][0], "name": "other"}] + p["actions"][1:])
        case(actions=[{**p["actions"][0], "extra": 1}] + p["actions"][1:])
    for value in (-1, -(2**63), 2**64 - 1, 0.5, True, None, "1"):
        case(seq=value)
        case(skeleton_version=value)
        if p["stamps"]:
            case(stamps={**p["stamps"], next(iter(p["stamps"])): value})
    case(stamps={**p["stamps"], "other_ns": 5})
    case(agent="bob")
    case(agent="al ice")
    case(v=[1, 0])
    case(v=[2, 1])
    case(n_dof=n_dof + 1)
    case(dof=p["dof"] + b"\0\0\0\0")
    case(extra=1)
    case(stamps=None)
    case(actions=None)
    cases.append({k: v for k, v in p.items() if k != "stamps"})
    cases.append({k: v for k, v in p.items() if k != "dof"})
    cases.append(dict(reversed(p.items())))
    return [_repack(prefix, c) for c in cases]


@pytest.mark.parametrize(("n_dof", "joints", "actions"),
                         [(40, False, 2), (1, True, 1), (0, False, 0), (128, True, 16)])
def test_damaged_frames_have_the_general_decoders_outcome(n_dof, joints, actions):
    rng = np.random.default_rng(n_dof + actions)
    encoder, decoder = PostureEncoder("alice"), FrameDecoder()
    good = [encoder.encode(_posture(rng, 70_000 + i, n_dof=n_dof, joints=joints,
                                    actions=actions, version=3)) for i in range(4)]
    assert _same(decoder, good[0])[0] == "ok"
    frame = good[1]
    damaged = list(_spoiled(frame))
    damaged += [frame[:cut] for cut in range(len(frame))]
    damaged += [frame + tail for tail in (b"\0", b"\xc0", frame)]
    # every byte of a small frame; of a large one the head, the tail and a sample between
    positions = range(len(frame)) if len(frame) < 700 else sorted(
        {*range(200), *range(len(frame) - 300, len(frame)),
         *(int(i) for i in rng.integers(0, len(frame), 100))})
    for at in positions:
        for value in {frame[at] ^ 0xFF, frame[at] ^ 0x01, 0x00, 0x7F, 0x80, 0xC0, 0xCB,
                      0xCF, 0xFF}:
            damaged.append(frame[:at] + bytes((value,)) + frame[at + 1:])
    outcomes = Counter()
    for bad in damaged:
        outcomes[_same(decoder, bad)[0]] += 1
        # and the template serves the good frames that follow (from the second on: a
        # damaged frame of another valid layout makes that layout the template)
        assert _same(decoder, good[2])[0] == "ok"
        fast = decoder.fast
        assert _same(decoder, good[3])[0] == "ok"
        assert decoder.fast == fast + 1
    assert outcomes["raised"] > len(frame)
    assert decoder.fast >= len(damaged)


def test_not_bytes_and_oversized_frames_go_to_the_general_decoder():
    rng = np.random.default_rng(3)
    encoder = PostureEncoder("alice")
    frames = [encoder.encode(_posture(rng, i)) for i in range(3)]
    limit = len(frames[0]) - 1
    decoder = FrameDecoder(max_size=limit)
    for frame in frames:
        expected = _outcome(lambda f: reference_decode(f, limit), frame)
        assert expected[0] == "raised"
        assert _outcome(decoder.decode, frame) == expected
    decoder = FrameDecoder()
    _same(decoder, frames[0])
    for frame in (bytearray(frames[1]), memoryview(frames[2])):
        expected = _outcome(reference_decode, frame)
        assert _outcome(decoder.decode, frame) == expected
    assert decoder.fast == 0


def test_a_hand_made_frame_of_the_same_layout_with_narrow_stamps_falls_back():
    """msgpack forms the template does not expect (a 0xcf stamp packed small, a 0xcb
    weight packed as float32) are read by the general decoder."""
    rng = np.random.default_rng(9)
    encoder, decoder = PostureEncoder("alice"), FrameDecoder()
    message = _posture(rng, 1000, stamps="all")
    _same(decoder, encoder.encode(message))
    frame = encoder.encode(_posture(rng, 1001, stamps="all"))
    prefix, p = _payload(frame)
    body = msgpack.packb(p, use_bin_type=True, use_single_float=True)
    wide_seq = frame.replace(b"seq\xcd\x03\xe9", b"seq\xcf" + struct.pack(">Q", 1001))
    assert wide_seq != frame
    for other in (prefix + body, wide_seq):
        assert _same(decoder, other)[0] == "ok"


def _subscribers(ctx: zmq.Context, endpoint: str) -> tuple[Subscriber, Subscriber]:
    new = Subscriber.recorder(endpoint, agents=["alice", "probe"],
                              topics=("posture", "sensors"), context=ctx)
    old = Subscriber.recorder(endpoint, agents=["alice", "probe"],
                              topics=("posture", "sensors"), context=ctx)
    old.decoder = SimpleNamespace(decode=lambda frame: reference_decode(frame,
                                                                        old.max_frame_size))
    return new, old


def test_a_subscriber_on_loopback_receives_what_the_general_decoder_gave():
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.linger = 0
    pub.sndhwm = 100_000
    port = pub.bind_to_random_port("tcp://127.0.0.1")
    new, old = _subscribers(ctx, f"tcp://127.0.0.1:{port}")
    rng = np.random.default_rng(17)
    probe = PostureEncoder("probe")
    alice = PostureEncoder("alice")
    sensors = SensorsEncoder("flock")
    try:
        got: dict[int, list] = {id(new): [], id(old): []}

        def probed(marker: int) -> bool:
            pub.send(probe.encode(_posture(rng, marker, n_dof=1, actions=0, agent="probe")))
            for sub in (new, old):
                while (msg := sub.recv(timeout=0.01)) is not None:
                    got[id(sub)].append(msg)
            return all(any(m.topic == "posture.probe" and m.seq == marker for m in msgs)
                       for msgs in got.values())

        assert wait_until(lambda: probed(0), timeout=20), "both subscribers connected"
        frames = []
        seq = 0
        for i in range(400):
            seq += 1 + (i % 37 == 0) * 3  # some gaps
            if i == 250:
                seq = 5  # a publisher restart
            frame = alice.encode(_posture(rng, seq, joints=i % 50 < 25, actions=i % 100 // 40,
                                          version=2))
            frames.append(frame)
            if i % 9 == 0:
                frames.extend(_spoiled(frame)[int(rng.integers(40))::41])
            if i % 23 == 0:
                frames.append(frame[:int(rng.integers(len(frame)))])
            if i % 3 == 0:
                frames.append(sensors.encode(_sensors(rng, i, 12, True, True, "all")))
                if i % 27 == 0:
                    frames.extend(_spoiled_sensors(frames[-1])[int(rng.integers(5))::6])
        for frame in frames:
            pub.send(frame)
        assert wait_until(lambda: probed(1), timeout=30), "every frame through"
    finally:
        new.close()
        old.close()
        pub.close(linger=0)
        ctx.term()
    received = {key: [m for m in msgs if m.topic != "posture.probe"]
                for key, msgs in got.items()}
    mine, theirs = received[id(new)], received[id(old)]
    assert len(mine) == len(theirs) > 500
    for a, b in zip(mine, theirs, strict=True):
        assert a.raw == b.raw
        for name in ("topic", "kind", "name", "seq", "body", "dof", "joints", "actions",
                     "stamps", "skeleton"):
            assert _describe(getattr(a, name)) == _describe(getattr(b, name)), name
        assert (a.age_ns is None) == (b.age_ns is None)
        assert (a.gm is None) == (a.kind == "sensors")
        assert a.gm is None or np.array_equal(a.gm, b.gm)
    assert new.errors == old.errors and sum(new.errors.values()) > 40
    for counter in ("received", "gaps", "restarts"):
        for topic in ("posture.alice", "sensors.flock"):
            assert getattr(new, counter)[topic] == getattr(old, counter)[topic]
    assert new.restarts["posture.alice"] >= 1 and new.gaps["posture.alice"] > 0
    assert new.decoder.fast > 400  # (the damaged frames of other valid layouts: general)


def _sensors(rng: np.random.Generator, seq: int, n: int, positions: bool,
             device_time: bool, stamps: str) -> SensorsMessage:
    return SensorsMessage(
        device="flock", seq=seq, orientations=_unit(rng, n), valid=np.ones(n, bool),
        positions=rng.uniform(-1, 1, (n, 3)) if positions else None,
        device_time=float(rng.uniform(0, 1e5)) if device_time else None,
        stamps=_posture(rng, seq, n_dof=0, stamps=stamps).stamps)


@pytest.mark.parametrize(("n", "positions", "device_time", "stamps"),
                         list(itertools.product([0, 1, 12, 16], [False, True], [False, True],
                                                STAMP_KINDS)))
def test_random_sensors_frames_equal_the_general_decoder(n, positions, device_time, stamps):
    rng = np.random.default_rng(abs(hash((n, positions, device_time, stamps))) % 10_000)
    encoder, decoder = SensorsEncoder("flock"), FrameDecoder()
    seqs = BOUNDARIES + [int(s) for s in rng.integers(0, 2**63, 12)]
    for seq in seqs:
        frame = encoder.encode(_sensors(rng, seq, n, positions, device_time, stamps))
        assert _same(decoder, frame)[0] == "ok"
    if stamps != "small":
        assert decoder.fast == len(seqs) - 1


def _spoiled_sensors(frame: bytes) -> list[bytes]:
    prefix, p = _payload(frame)
    n = p["n_sensors"]
    cases: list[dict] = []

    def case(**changes: Any) -> None:
        cases.append({**p, **changes})

    orientations = np.frombuffer(p["orientations"], "<f4").reshape(n, 4)
    for bad in (np.nan, np.inf, 3e38, 0.0, 1.01):
        spoilt = orientations.copy()
        spoilt[-1] = [bad, 0, 0, 0]
        case(orientations=spoilt.tobytes())
        if p["positions"] is not None:
            positions = np.frombuffer(p["positions"], "<f4").copy()
            positions[-1] = bad
            case(positions=positions.tobytes())
        valid = bytearray(p["valid"])
        valid[-1] = 0  # an invalid sensor may carry anything
        case(orientations=spoilt.tobytes(), valid=bytes(valid))
    for value in (math.nan, math.inf, 1, None, "1", True):
        case(device_time=value)
    case(valid=b"\x02" * n)
    case(valid=b"\x01" * (n + 1))
    case(n_sensors=n + 1)
    case(device="other")
    case(positions=None)
    case(seq=-1)
    case(seq=1.0)
    case(extra=1)
    cases.append(dict(reversed(p.items())))
    return [_repack(prefix, c) for c in cases]


@pytest.mark.parametrize(("n", "positions", "device_time"),
                         [(12, True, True), (3, False, False), (1, True, False)])
def test_damaged_sensors_frames_have_the_general_decoders_outcome(n, positions, device_time):
    rng = np.random.default_rng(n)
    encoder, decoder = SensorsEncoder("flock"), FrameDecoder()
    good = [encoder.encode(_sensors(rng, 100 + i, n, positions, device_time, "all"))
            for i in range(4)]
    assert _same(decoder, good[0])[0] == "ok"
    frame = good[1]
    damaged = _spoiled_sensors(frame) + [frame[:cut] for cut in range(len(frame))]
    damaged += [frame + b"\0"]
    for at in range(len(frame)):
        for value in {frame[at] ^ 0xFF, frame[at] ^ 0x01, 0x00, 0x7F, 0xC0, 0xCB}:
            damaged.append(frame[:at] + bytes((value,)) + frame[at + 1:])
    outcomes = Counter()
    for bad in damaged:
        outcomes[_same(decoder, bad)[0]] += 1
        assert _same(decoder, good[2])[0] == "ok"
        fast = decoder.fast
        assert _same(decoder, good[3])[0] == "ok"
        assert decoder.fast == fast + 1
    assert outcomes["raised"] > len(frame)
