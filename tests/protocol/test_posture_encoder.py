"""The template encoders of postures and sensors give the general encoder's bytes, exactly.

Over every layout the daemon publishes (joints, bones with and without a subset and a
rig, timecode, stamps present or not), sequence numbers and other ints across msgpack's
width boundaries, random values; a message it cannot vouch for goes to the general
encoder (which names the bad field); and through the daemon's Publisher on a real
loopback socket a Subscriber decodes the same postures as from the general encoder. The
same for a device's sensors frames.
"""

from __future__ import annotations

import itertools
import time

import msgpack
import numpy as np
import pytest
import zmq
from support import wait_until
from support.run_daemon import RunningDaemon, flock_rig

from mocapd.daemon.publisher import PostureRecording, Publisher, read_posture_recording
from mocapd.drivers.frame import SensorFrame
from mocapd.protocol import Subscriber, codec
from mocapd.protocol.posture_encoder import (
    PostureEncoder,
    SensorsEncoder,
    array_header,
    bin_header,
    pack_uint,
)
from mocapd.protocol.schema import (
    ActionInfo,
    PostureMessage,
    ProtocolError,
    SensorsMessage,
    Stamps,
)
from mocapd.simulators.flock import FlockSimulator

#: ints on both sides of every msgpack uint width boundary
BOUNDARIES = [0, 1, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**32 + 1,
              2**63, 2**64 - 1]


def _unit(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    q = rng.normal(size=4 if n is None else (n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _posture(rng: np.random.Generator, seq: int, *, n_dof: int = 40, joints: bool = False,
             bones: str | None = None, timecode: bool = False, stamps: str = "all",
             actions: int = 2, agent: str = "alice") -> PostureMessage:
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
    m = PostureMessage(
        agent=agent, seq=seq, skeleton_version=seq % 300,
        dof=rng.uniform(-3, 3, n_dof), gm_position=rng.uniform(-2, 2, 3),
        gm_quaternion=_unit(rng),
        joints=rng.uniform(-2, 2, (n_dof // 3 + 1, 3)) if joints else None,
        actions=[ActionInfo(f"act{i}", kinds[i % len(kinds)], "active",
                            float(rng.uniform(0, 1))) for i in range(actions)],
        stamps=Stamps(**stamp_values),
    )
    if bones is not None:
        n = 6
        m.bones = _unit(rng, n)
        m.bones_root = rng.uniform(-1, 1, 3)
        m.bone_indices = np.array([0, 2, 3, 7, 9, 200]) if bones in ("subset", "both") else None
        m.bones_rig = "mixamo" if bones in ("rig", "both") else None
    if timecode:
        m.timecode, m.frame, m.timecode_rate = "10:20:30;04", seq, "29.97df"
    return m


LAYOUTS = list(itertools.product([False, True], [None, "all", "subset", "rig", "both"],
                                 [False, True], ["all", "some", "none", "small"]))


@pytest.mark.parametrize(("joints", "bones", "timecode", "stamps"), LAYOUTS)
def test_every_layout_is_byte_identical_across_int_widths(joints, bones, timecode, stamps):
    rng = np.random.default_rng(len(LAYOUTS) + hash((joints, bones, timecode, stamps)) % 1000)
    encoder = PostureEncoder("alice")
    for seq in BOUNDARIES + [int(s) for s in rng.integers(0, 2**63, 20)]:
        message = _posture(rng, seq, joints=joints, bones=bones, timecode=timecode,
                           stamps=stamps)
        assert encoder.encode(message) == codec.encode(message), seq
    assert encoder.general == 0  # every one of them took the template


def test_layout_changes_every_posture_stay_identical():
    """DOF counts, joints, bones, timecode and actions switching from one posture to the
    next: each posture is encoded on its own layout."""
    rng = np.random.default_rng(7)
    encoder = PostureEncoder("bob")
    for seq in range(400):
        message = _posture(
            rng, seq, agent="bob", n_dof=int(rng.choice([1, 40, 63, 64, 128])),
            joints=bool(rng.integers(2)), bones=[None, "all", "both"][seq % 3],
            timecode=seq % 4 == 0, stamps=["all", "some", "none", "small"][seq % 4],
            actions=int(rng.choice([0, 1, 15, 16, 17])),
        )
        assert encoder.encode(message) == codec.encode(message), seq
    assert encoder.fast == 400


def test_helpers_pack_as_msgpack():
    for n in BOUNDARIES:
        assert pack_uint(n) == msgpack.packb(n)
    for n in (0, 15, 16, 255, 256, 65535, 65536):
        assert array_header(n) + b"\0" * n == msgpack.packb([0] * n)
        assert bin_header(n) + b"\0" * n == msgpack.packb(b"\0" * n)


@pytest.mark.parametrize("spoil", [
    "nan_dof", "inf_joints", "huge_dof", "bad_quaternion", "bad_bone", "negative_seq",
    "float_seq", "bool_stamp", "numpy_stamp", "int_weight", "weight_above_one",
    "bad_timecode", "unsorted_indices", "list_dof", "float32_dof", "other_agent",
])
def test_what_the_template_cannot_vouch_for_goes_to_the_general_encoder(spoil):
    rng = np.random.default_rng(3)
    encoder = PostureEncoder("alice")
    m = _posture(rng, 1000, joints=True, bones="both", timecode=True)
    if spoil == "nan_dof":
        m.dof[3] = np.nan
    elif spoil == "inf_joints":
        m.joints[1, 2] = np.inf
    elif spoil == "huge_dof":
        m.dof[0] = 1e39  # beyond float32
    elif spoil == "bad_quaternion":
        m.gm_quaternion = np.array([1.0, 0.1, 0.0, 0.0])
    elif spoil == "bad_bone":
        m.bones[2] = [0.5, 0.0, 0.0, 0.0]
    elif spoil == "negative_seq":
        m.seq = -1
    elif spoil == "float_seq":
        m.seq = 3.0
    elif spoil == "bool_stamp":
        m.stamps.solve_ns = True
    elif spoil == "numpy_stamp":
        m.stamps.solve_ns = np.int64(2**40)
    elif spoil == "int_weight":
        m.actions[0].weight = 1
    elif spoil == "weight_above_one":
        m.actions[0].weight = 1.0000001
    elif spoil == "bad_timecode":
        m.timecode = "25:00:00:00"
    elif spoil == "unsorted_indices":
        m.bone_indices = np.array([0, 3, 2, 7, 9, 200])
    elif spoil == "list_dof":
        m.dof = m.dof.tolist()
    elif spoil == "float32_dof":
        m.dof = m.dof.astype(np.float32)
        # float32 is a plain array the template takes: still the same bytes
        assert encoder.encode(m) == codec.encode(m) and encoder.fast == 1
        return
    elif spoil == "other_agent":
        m.agent = "carol"
    try:
        expected = codec.encode(m)
    except ProtocolError as exc:
        with pytest.raises(ProtocolError) as raised:
            encoder.encode(m)
        assert raised.value.field == exc.field
    else:
        assert encoder.encode(m) == expected
    assert encoder.fast == 0


def test_the_daemon_publisher_sends_and_records_what_a_subscriber_decoded_before(tmp_path):
    """Publisher.posture on a real loopback XPUB: the frames a raw SUB receives are the
    general encoder's bytes of the same message, a Subscriber decodes them, and a posture
    recording holds the same payloads."""
    ctx = zmq.Context()
    pub = Publisher.bind(ctx, "tcp://127.0.0.1:*", send_hwm=10000)
    endpoint = pub.socket.getsockopt_string(zmq.LAST_ENDPOINT)
    raw = ctx.socket(zmq.SUB)
    raw.linger = 0
    raw.subscribe(b"posture.alice")
    raw.connect(endpoint)
    sub = Subscriber(endpoint, agents=["alice"], topics=["posture"], keep_all=True,
                     context=ctx)
    try:
        got_subs: list[bytes] = []
        assert wait_until(lambda: got_subs.extend(pub.subscriptions())
                          or sum(s.startswith(b"posture") for s in got_subs) >= 2,
                          timeout=10), "both posture subscriptions at the publisher"
        rec = PostureRecording(tmp_path / "alice.mpk", "alice", {"seq": 0})
        pub.recordings["alice"] = [rec]
        rng = np.random.default_rng(11)
        sent = []
        for i in range(300):
            gm = np.eye(4)
            gm[:3, 3] = rng.uniform(-1, 1, 3)
            n = 6
            bones = (rng.uniform(-1, 1, 3), _unit(rng, n),
                     np.array([1, 2, 4, 5, 8, 9]) if i % 2 else None,
                     "mixamo" if i % 3 == 0 else None) if i % 5 < 3 else None
            timecode = ("01:00:00:00", 90000 + i, "30") if i % 7 < 4 else None
            stamps = Stamps(sample_ns=time.monotonic_ns(), receive_ns=i or None)
            actions = [ActionInfo("breath", "breathing", "active", float(rng.uniform()))]
            joints = rng.uniform(-1, 1, (14, 3)) if i % 2 else None
            assert pub.posture("alice", 2, rng.uniform(-1, 1, 40), gm, joints, actions,
                               stamps, bones, timecode)
            sent.append((gm, joints, actions, stamps, bones, timecode))
        rec.close()
        frames = []
        assert wait_until(lambda: _drain(raw, frames) >= 300, timeout=20), len(frames)
        decoded = []
        assert wait_until(lambda: _drain_sub(sub, decoded) >= 300, timeout=20), len(decoded)
    finally:
        sub.close()
        raw.close(linger=0)
        pub.close()
        ctx.term()
    assert pub._posture_encoders["alice"].fast == 300
    _, recorded = read_posture_recording(tmp_path / "alice.mpk")
    assert len(recorded) == 300
    for seq, frame in enumerate(frames):
        message = codec.decode(frame).message
        assert message.seq == seq
        assert codec.encode(message) == frame  # what the general encoder makes of it
        assert decoded[seq].raw == frame
        got = decoded[seq].body
        for name in ("seq", "skeleton_version", "agent", "timecode", "frame", "timecode_rate",
                     "bones_rig", "stamps", "actions"):
            assert getattr(got, name) == getattr(message, name) == getattr(
                recorded[seq], name), name
        for name in ("dof", "gm_position", "gm_quaternion", "joints", "bones", "bones_root",
                     "bone_indices"):
            a, b = getattr(got, name), getattr(message, name)
            assert (a is None and b is None) or np.array_equal(a, b), name
        gm, joints, _, stamps, bones, timecode = sent[seq]
        assert np.array_equal(got.gm_position, gm[:3, 3].astype(np.float32))
        assert (got.joints is None) == (joints is None)
        assert (got.bones is None) == (bones is None)
        assert got.timecode == (timecode and timecode[0])
        assert got.stamps.sample_ns == stamps.sample_ns


def _drain(sock: zmq.Socket, out: list[bytes]) -> int:
    while sock.poll(0):
        out.append(sock.recv())
    return len(out)


def _drain_sub(sub: Subscriber, out: list) -> int:
    while (msg := sub.recv(timeout=0.05)) is not None:
        out.append(msg)
    return len(out)


def _sensors(rng: np.random.Generator, seq: int, n: int, positions: bool,
             device_time: bool, stamps: str) -> SensorsMessage:
    now = time.monotonic_ns()
    stamp_values = {"all": dict(receive_ns=now - 100, decode_ns=now - 50, publish_ns=now,
                                publish_wall_ns=time.time_ns()),
                    "none": {},
                    "small": dict(receive_ns=seq % 2**64, publish_ns=2**32 - (seq % 2))}[stamps]
    return SensorsMessage(
        device="flock", seq=seq, orientations=_unit(rng, n), valid=np.ones(n, bool),
        positions=rng.uniform(-1, 1, (n, 3)) if positions else None,
        device_time=float(rng.uniform(0, 1e5)) if device_time else None,
        stamps=Stamps(**stamp_values))


@pytest.mark.parametrize(("n", "positions", "device_time", "stamps"), list(itertools.product(
    [0, 1, 12, 64], [False, True], [False, True], ["all", "none", "small"])))
def test_sensors_frames_are_byte_identical(n, positions, device_time, stamps):
    rng = np.random.default_rng(n * 8 + positions * 4 + device_time * 2)
    encoder = SensorsEncoder("flock")
    for seq in BOUNDARIES + [int(s) for s in rng.integers(0, 2**63, 10)]:
        message = _sensors(rng, seq, n, positions, device_time, stamps)
        assert encoder.encode(message) == codec.encode(message), seq
    assert encoder.general == 0


@pytest.mark.parametrize("spoil", ["invalid_sensor_nan", "bad_quaternion", "nan_position",
                                   "int_valid", "numpy_time", "inf_time", "other_device"])
def test_sensors_frames_the_template_cannot_vouch_for_go_to_the_general_encoder(spoil):
    rng = np.random.default_rng(5)
    encoder = SensorsEncoder("flock")
    m = _sensors(rng, 300, 12, True, True, "all")
    if spoil == "invalid_sensor_nan":  # allowed: an invalid sensor may carry NaN
        m.valid[3] = False
        m.orientations[3] = np.nan
    elif spoil == "bad_quaternion":
        m.orientations[2] = [1.0, 0.05, 0.0, 0.0]
    elif spoil == "nan_position":
        m.positions[5, 1] = np.nan
    elif spoil == "int_valid":
        m.valid = np.ones(12, np.uint8)
    elif spoil == "numpy_time":
        m.device_time = np.float64(12.5)
    elif spoil == "inf_time":
        m.device_time = float("inf")
    elif spoil == "other_device":
        m.device = "polhemus"
    try:
        expected = codec.encode(m)
    except ProtocolError as exc:
        with pytest.raises(ProtocolError) as raised:
            encoder.encode(m)
        assert raised.value.field == exc.field
    else:
        assert encoder.encode(m) == expected
    assert encoder.fast == 0


def test_the_daemon_publisher_sends_sensors_frames_a_subscriber_decodes():
    """Publisher.sensors of SensorFrames on a real loopback XPUB: a Subscriber gets every
    frame, decoded, and each frame is the general encoder's bytes of its message."""
    ctx = zmq.Context()
    pub = Publisher.bind(ctx, "tcp://127.0.0.1:*", send_hwm=10000)
    endpoint = pub.socket.getsockopt_string(zmq.LAST_ENDPOINT)
    sub = Subscriber(endpoint, agents=None, topics=["sensors"], keep_all=True,
                     context=ctx)
    rng = np.random.default_rng(2)
    frames = []
    try:
        subs: list[bytes] = []
        assert wait_until(lambda: subs.extend(pub.subscriptions())
                          or any(s.startswith(b"sensors") for s in subs), timeout=10)
        for i in range(200):
            frame = SensorFrame(device="flock", sequence=i * 300, position=rng.uniform(
                -1, 1, (12, 3)), orientation=_unit(rng, 12), valid=np.ones(12, bool),
                received_ns=time.monotonic_ns(), decoded_ns=time.monotonic_ns(),
                device_time=i / 64 if i % 2 else None, has_position=i % 3 != 0)
            frames.append(frame)
            assert pub.sensors(frame)
        got = []
        assert wait_until(lambda: _drain_sub(sub, got) >= 200, timeout=20), len(got)
    finally:
        sub.close()
        pub.close()
        ctx.term()
    assert pub._sensors_encoders["flock"].fast == 200
    for frame, msg in zip(frames, got, strict=True):
        body = msg.body
        assert body.seq == frame.sequence
        assert codec.encode(body) == msg.raw
        assert np.array_equal(body.orientations, frame.orientation.astype(np.float32))
        assert (body.positions is None) == (not frame.has_position)
        assert body.device_time == frame.device_time


def test_a_running_daemon_publishes_the_general_encoders_bytes(tmp_path):
    """``mocapd run`` on a simulated Flock: every posture and sensors frame a Subscriber
    receives decodes, and is exactly what the general encoder makes of the decoded
    message; posture sequence numbers are contiguous."""
    sim = FlockSimulator(birds=1, autoconfig_s=0.05).start()
    control, publish = f"ipc://{tmp_path}/control", f"ipc://{tmp_path}/publish"
    rig = flock_rig(tmp_path, sim.path, control, publish)
    got: dict[str, list] = {"posture": [], "sensors": []}

    def collect(sub: Subscriber) -> bool:
        msg = sub.recv(timeout=0.05)
        if msg is not None:
            got[msg.kind].append(msg)
        return len(got["posture"]) >= 40 and len(got["sensors"]) >= 40

    try:
        with RunningDaemon(rig, control) as daemon:
            daemon.wait_for_state("streaming")
            with Subscriber(publish, agents=None, topics=["posture", "sensors"],
                            keep_all=True) as sub:
                assert wait_until(lambda: collect(sub), 60.0), {
                    k: len(v) for k, v in got.items()}
    finally:
        sim.stop()
    for msg in got["posture"] + got["sensors"]:
        assert codec.encode(msg.body) == msg.raw
    seqs = [m.seq for m in got["posture"]]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert all(m.body.agent == "alice" and m.body.actions for m in got["posture"])
