"""Wire format of the PUB stream: topics, frames, every message kind, validation."""

from __future__ import annotations

import contextlib
import struct
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapd.protocol import codec, topics
from mocapd.protocol.schema import (
    ActionInfo,
    ActionStatus,
    AgentStatus,
    DaemonStatus,
    DeviceStatus,
    PostureMessage,
    ProtocolError,
    SensorsMessage,
    Stamps,
    StatusMessage,
)
from mocapd.protocol.skeleton_message import GeometryInfo, JointInfo, SkeletonMessage


def sample_posture(agent: str = "alice", seq: int = 7, n_dof: int = 128, version: int = 3,
                   joints: bool = True) -> PostureMessage:
    rng = np.random.default_rng(seq)
    q = rng.normal(size=4)
    return PostureMessage(
        agent=agent,
        seq=seq,
        skeleton_version=version,
        dof=rng.uniform(-3, 3, n_dof),
        gm_position=np.array([0.5, 0.9, -1.25]),
        gm_quaternion=q / np.linalg.norm(q),
        joints=rng.uniform(-2, 2, (20, 3)) if joints else None,
        actions=[ActionInfo("mocap", "live_mocap", "active", 1.0),
                 ActionInfo("breath", "breathing", "starting", 0.25)],
        stamps=Stamps(sample_ns=100, receive_ns=110, decode_ns=120, solve_ns=130, blend_ns=140,
                      publish_ns=150, publish_wall_ns=1_800_000_000_000_000_000),
    )


def sample_skeleton(agent: str = "alice", version: int = 3, seq: int = 0) -> SkeletonMessage:
    offsets = np.tile(np.eye(4), (4, 1, 1))
    offsets[1:, 1, 3] = [0.1, 0.3, 0.3]
    return SkeletonMessage(
        agent=agent, seq=seq, skeleton_version=version, skeleton_name="arm",
        node_names=["gm", "shoulder", "elbow", "hand"],
        parents=np.array([-1, 0, 1, 2]),
        node_types=np.array([2, 1, 1, 3]),
        node_dof=np.array([-1, 0, 1, -1]),
        offsets=offsets,
        gm_node=0,
        dof_names=["shoulder_flexion", "elbow_flexion"],
        dof_nodes=np.array([1, 2]),
        dof_axes=np.array([[1.0, 0, 0], [1.0, 0, 0]]),
        dof_limits=np.array([[-1.0, 3.0], [0.0, 2.5]]),
        rest_dof=np.array([0.0, 0.1]),
        joints=[JointInfo("shoulder", np.array([0]), 1, "U_ARM"),
                JointInfo("elbow", np.array([1]), 2, "L_ARM")],
        body_parts={"U_ARM": np.array([0]), "L_ARM": np.array([1])},
        segments={"upper_arm": 1, "forearm": 2},
        geometries=[GeometryInfo("forearm", "capsule", 2, np.array([0.04, 0.3]), np.eye(4))],
    )


def sample_sensors(n: int = 3) -> SensorsMessage:
    orientations = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    orientations[1] = [0.0, 0.0, 1.0, 0.0]
    positions = np.arange(n * 3, dtype=float).reshape(n, 3) * 0.01
    valid = np.ones(n, dtype=bool)
    valid[-1] = False
    positions[-1] = np.nan  # an invalid sensor may carry NaN
    return SensorsMessage(device="flock", seq=42, orientations=orientations, valid=valid,
                          positions=positions, device_time=12.5,
                          stamps=Stamps(receive_ns=5, decode_ns=6))


def sample_status() -> StatusMessage:
    return StatusMessage(
        seq=9,
        devices=[DeviceStatus("flock", "flock", "streaming", 103.5, 5000,
                              {"lost_sync": 2}, 0.012),
                 DeviceStatus("hydra", "hydra", "waiting_for_port", 0.0, 0, {}, None)],
        agents=[AgentStatus("alice", [ActionStatus("mocap", "live_mocap", "active", 1.0, 0,
                                                   "blended")])],
        daemon=DaemonStatus(uptime_s=12.0, loop_rate_hz=100.0,
                            published={"posture": 1200, "status": 12}, dropped=1, late=3,
                            warm_ups=1190),
        stamps=Stamps(publish_ns=99, publish_wall_ns=100),
    )


def payload_of(frame: bytes) -> dict:
    _, body = codec.split_frame(frame)
    return msgpack.unpackb(body, raw=False)


def reframe(frame: bytes, payload: dict) -> bytes:
    topic, _ = codec.split_frame(frame)
    return codec.join_frame(topic, codec.pack(payload))


# --------------------------------------------------------------------------- topics


def test_topic_helpers_and_exact_subscription_prefix():
    assert topics.posture_topic("alice") == "posture.alice"
    assert topics.parse_topic("sensors.fastrak-2") == ("sensors", "fastrak-2")
    assert topics.parse_topic("status") == ("status", None)
    assert topics.subscription("posture", "arm") == b"posture.arm\0"
    # The terminator keeps "arm" from matching "arm2".
    assert not (b"posture.arm2\0" + b"x").startswith(topics.subscription("posture", "arm"))
    assert topics.subscription("posture") == b"posture."
    for bad in ("a.b", "", "x" * 65, "caf\u00e9", "a b", "a\0"):
        with pytest.raises(ProtocolError):
            topics.posture_topic(bad)
    for bad in ("posture", "posture.", "bogus.x", "status.x"):
        with pytest.raises(ProtocolError):
            topics.parse_topic(bad)


def test_subscription_events_and_matching_names():
    assert topics.parse_subscription(b"\x01skeleton.bob\0") == (True, b"skeleton.bob\0")
    assert topics.parse_subscription(b"\x00posture.") == (False, b"posture.")
    assert topics.parse_subscription(b"") is None
    agents = ["bob", "bob2", "alice"]
    assert topics.matching_names(b"skeleton.", "skeleton", agents) == agents
    assert topics.matching_names(b"", "skeleton", agents) == agents
    assert topics.matching_names(b"skeleton.bob\0", "skeleton", agents) == ["bob"]
    assert topics.matching_names(b"skeleton.b", "skeleton", agents) == ["bob", "bob2"]
    assert topics.matching_names(b"posture.", "skeleton", agents) == []


# --------------------------------------------------------------------------- round trips


def test_posture_round_trip_and_frame_layout():
    msg = sample_posture()
    frame = codec.encode(msg)
    assert frame.startswith(b"posture.alice\0")
    decoded = codec.decode(frame)
    assert (decoded.topic, decoded.kind, decoded.name) == ("posture.alice", "posture", "alice")
    got = decoded.message
    assert isinstance(got, PostureMessage)
    assert got.seq == 7 and got.skeleton_version == 3
    np.testing.assert_array_equal(got.dof, msg.dof.astype(np.float32))
    np.testing.assert_array_equal(got.joints, msg.joints.astype(np.float32))
    np.testing.assert_allclose(got.gm, msg.gm, atol=1e-6)
    assert got.actions == msg.actions
    assert got.stamps == msg.stamps


def test_posture_without_optional_parts():
    msg = sample_posture(joints=False)
    msg.actions = []
    msg.stamps = Stamps(publish_ns=5)
    payload = payload_of(codec.encode(msg))
    assert "joints" not in payload and "n_nodes" not in payload
    assert payload["stamps"] == {"publish_ns": 5}  # stages without a stamp are absent
    got = codec.decode(codec.encode(msg)).message
    assert got.joints is None and got.actions == [] and got.stamps.solve_ns is None


def test_gm_matrix_from_position_and_quaternion():
    msg = sample_posture()
    # 90 degrees about Y: x axis goes to -z.
    msg.gm_quaternion = np.array([np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0])
    gm = codec.decode(codec.encode(msg)).message.gm
    np.testing.assert_allclose(gm[:3, 0], [0, 0, -1], atol=1e-6)
    np.testing.assert_allclose(gm[:3, 3], [0.5, 0.9, -1.25], atol=1e-6)
    np.testing.assert_array_equal(gm[3], [0, 0, 0, 1])


def test_float_arrays_are_little_endian_float32_bin():
    msg = sample_posture(n_dof=3, joints=False)
    msg.dof = np.array([1.0, -2.5, 0.125])
    payload = payload_of(codec.encode(msg))
    assert isinstance(payload["dof"], bytes)
    # 1.0 = 0x3f800000, -2.5 = 0xc0200000, 0.125 = 0x3e000000, least significant byte first.
    assert payload["dof"] == bytes.fromhex("0000803f" "000020c0" "0000003e")
    assert payload["gm_position"] == struct.pack("<3f", 0.5, 0.9, -1.25)


def test_skeleton_round_trip():
    msg = sample_skeleton()
    frame = codec.encode(msg)
    assert frame.startswith(b"skeleton.alice\0")
    got = codec.decode(frame).message
    assert isinstance(got, SkeletonMessage)
    assert got.node_names == msg.node_names and got.dof_names == msg.dof_names
    for name in ("parents", "node_types", "node_dof", "dof_nodes"):
        np.testing.assert_array_equal(getattr(got, name), getattr(msg, name))
    for name in ("offsets", "dof_axes", "dof_limits", "rest_dof"):
        np.testing.assert_allclose(getattr(got, name), getattr(msg, name), atol=1e-7)
    assert [j.name for j in got.joints] == ["shoulder", "elbow"]
    np.testing.assert_array_equal(got.body_parts["L_ARM"], [1])
    assert got.segments == {"upper_arm": 1, "forearm": 2}
    np.testing.assert_allclose(got.geometries[0].size, [0.04, 0.3], atol=1e-7)
    assert got.n_nodes == 4 and got.n_dof == 2 and got.skeleton_version == 3


def test_skeleton_from_a_skeleton_object():
    # The attribute names of mocapd.animation.skeleton.Skeleton; the protocol room imports no core.
    fake = SimpleNamespace(
        name="arm", version=4, node_names=["gm", "shoulder"],
        parents=np.array([-1, 0], dtype=np.int32), node_types=np.array([2, 1], dtype=np.int8),
        local_offsets=np.tile(np.eye(4), (2, 1, 1)), node_dof=np.array([-1, 0]), gm_node=0,
        dof_names=["shoulder_flexion"], dof_node=np.array([1]), dof_axes=np.array([[0.0, 0, 1]]),
        dof_limits=np.array([[-1.0, 1.0]]), rest_dof=np.zeros(1),
        joints=[SimpleNamespace(name="shoulder", dofs=np.array([0]), node=1, body_part="U_ARM")],
        body_parts={"U_ARM": np.array([0])}, segments={"upper_arm": 1}, geometries=[],
    )
    msg = SkeletonMessage.from_skeleton(fake, agent="bob")
    got = codec.decode(codec.encode(msg)).message
    assert got.agent == "bob" and got.skeleton_version == 4 and got.skeleton_name == "arm"
    np.testing.assert_array_equal(got.node_types, [2, 1])


def test_skeleton_message_of_the_humanoid():
    humanoid = pytest.importorskip("mocapd.models.humanoid")
    skeleton = humanoid.build_humanoid()
    frame = codec.encode(SkeletonMessage.from_skeleton(skeleton, agent="alice"))
    got = codec.decode(frame).message
    assert got.n_dof == skeleton.n_dof == 128 and got.n_nodes == skeleton.n_nodes
    assert got.dof_names == list(skeleton.dof_names)
    np.testing.assert_array_equal(got.parents, skeleton.parents)
    np.testing.assert_allclose(got.offsets, skeleton.local_offsets, atol=1e-6)
    assert {k: list(v) for k, v in got.body_parts.items()} == {
        k: list(v) for k, v in skeleton.body_parts.items()
    }
    assert len(frame) < 64 * 1024


def test_sensors_round_trip_keeps_invalid_nan_and_mask():
    msg = sample_sensors()
    frame = codec.encode(msg)
    assert frame.startswith(b"sensors.flock\0")
    got = codec.decode(frame).message
    assert isinstance(got, SensorsMessage)
    np.testing.assert_array_equal(got.valid, [True, True, False])
    np.testing.assert_array_equal(got.orientations, msg.orientations.astype(np.float32))
    np.testing.assert_array_equal(got.positions[:2], msg.positions[:2].astype(np.float32))
    assert np.isnan(got.positions[2]).all()
    assert got.device_time == 12.5 and got.stamps.receive_ns == 5
    assert payload_of(frame)["valid"] == b"\x01\x01\x00"


def test_sensors_of_an_orientation_only_device_from_a_sensor_frame():
    from mocapd.drivers.frame import SensorFrame

    frame = SensorFrame.empty("xsens", 2, has_position=False)
    frame.valid[:] = True
    frame.sequence, frame.received_ns, frame.decoded_ns = 11, 1000, 1200
    msg = SensorsMessage.from_sensor_frame(frame)
    got = codec.decode(codec.encode(msg)).message
    assert got.positions is None and got.seq == 11 and got.stamps.decode_ns == 1200


def test_status_round_trip():
    msg = sample_status()
    frame = codec.encode(msg)
    assert frame.startswith(b"status\0")
    got = codec.decode(frame).message
    assert got == msg


def test_a_status_without_warm_ups_reads_as_none_run():
    """A daemon from before the warm-up does not send ``daemon.warm_ups``."""
    frame = codec.encode(sample_status())
    payload = payload_of(frame)
    del payload["daemon"]["warm_ups"]
    assert codec.decode(reframe(frame, payload)).message.daemon.warm_ups == 0


# --------------------------------------------------------------------------- malformed


def test_not_msgpack_and_bad_frames():
    with pytest.raises(ProtocolError) as err:
        codec.decode(b"posture.alice\0\xc1\xc1")
    assert err.value.field == "payload"
    with pytest.raises(ProtocolError) as err:
        codec.decode(b"no terminator at all")
    assert err.value.field == "topic"
    with pytest.raises(ProtocolError) as err:
        codec.decode(b"weird.alice\0" + codec.pack({}))
    assert err.value.field == "topic"
    with pytest.raises(ProtocolError) as err:
        codec.decode(b"posture.alice\0" + codec.pack([1, 2]))
    assert err.value.field == "payload"
    with pytest.raises(ProtocolError) as err:
        codec.decode(b"posture.alice\0" + codec.pack({"v": [1, 0]}) + b"\x00")
    assert "msgpack" in str(err.value)


@pytest.mark.parametrize(
    ("field", "value", "fragment"),
    [
        ("seq", "7", "expected int"),
        ("seq", -1, "below the minimum"),
        ("agent", 5, "expected str"),
        ("skeleton_version", 1.5, "expected int"),
        ("dof", [0.0] * 128, "expected bin"),
        ("dof", b"\0" * 12, "expected 512 bytes"),
        ("n_dof", True, "expected int"),
        ("gm_position", b"\0" * 16, "expected 12 bytes"),
        ("gm_quaternion", struct.pack("<4f", 2, 0, 0, 0), "unit length"),
        ("joints", b"\0" * 7, "expected 240 bytes"),
        ("actions", {"a": 1}, "expected an array"),
        ("stamps", [1], "expected a map"),
    ],
)
def test_posture_field_errors_name_the_field(field, value, fragment):
    frame = codec.encode(sample_posture())
    payload = payload_of(frame)
    payload[field] = value
    with pytest.raises(ProtocolError) as err:
        codec.decode(reframe(frame, payload))
    assert err.value.field == field
    assert fragment in str(err.value)


def test_nested_and_missing_fields_are_named():
    frame = codec.encode(sample_posture())
    payload = payload_of(frame)
    payload["actions"][1]["weight"] = "high"
    with pytest.raises(ProtocolError) as err:
        codec.decode(reframe(frame, payload))
    assert err.value.field == "actions[1].weight"

    payload = payload_of(frame)
    payload["stamps"]["blend_ns"] = -5
    with pytest.raises(ProtocolError) as err:
        codec.decode(reframe(frame, payload))
    assert err.value.field == "stamps.blend_ns"

    for missing in ("seq", "agent", "dof", "gm_quaternion", "n_dof"):
        payload = payload_of(frame)
        del payload[missing]
        with pytest.raises(ProtocolError) as err:
            codec.decode(reframe(frame, payload))
        assert err.value.field == missing and "missing" in str(err.value)


def test_nan_in_a_posture_is_refused():
    frame = codec.encode(sample_posture(n_dof=2, joints=False))
    payload = payload_of(frame)
    payload["dof"] = struct.pack("<2f", 0.0, float("nan"))
    with pytest.raises(ProtocolError) as err:
        codec.decode(reframe(frame, payload))
    assert err.value.field == "dof" and "NaN" in str(err.value)
    msg = sample_posture()
    msg.dof[5] = np.inf
    with pytest.raises(ProtocolError, match="dof"):
        codec.encode(msg)
    msg = sample_posture()
    msg.dof[5] = 1e39  # representable in float64, infinite in float32
    with pytest.raises(ProtocolError, match="dof"):
        codec.encode(msg)


def test_schema_versioning():
    frame = codec.encode(sample_posture())
    payload = payload_of(frame)
    payload["v"] = [2, 0]
    with pytest.raises(ProtocolError) as err:
        codec.decode(reframe(frame, payload))
    assert err.value.field == "v" and "major version 2" in str(err.value)
    payload["v"] = "1.0"
    with pytest.raises(ProtocolError) as err:
        codec.decode(reframe(frame, payload))
    assert err.value.field == "v"
    # A newer minor version with fields this client does not know still decodes.
    payload = payload_of(frame)
    payload["v"] = [1, 7]
    payload["future_field"] = {"anything": [1, 2, 3]}
    payload["stamps"]["gpu_ns"] = 12
    assert codec.decode(reframe(frame, payload)).message.seq == 7


def test_topic_and_payload_name_must_agree():
    frame = codec.encode(sample_posture(agent="alice"))
    forged = b"posture.bob\0" + frame[len(b"posture.alice\0"):]
    with pytest.raises(ProtocolError) as err:
        codec.decode(forged)
    assert err.value.field == "agent"


def test_skeleton_index_errors():
    frame = codec.encode(sample_skeleton())
    cases = [
        ("parents", [-1, 0, 3, 2], "parents[2]"),  # parent after its child
        ("parents", [-1, -1, 1, 2], "parents"),  # two roots
        ("node_types", [2, 1, 1, 9], "node_types[3]"),
        ("dof_nodes", [1, 4], "dof_nodes[1]"),
        ("node_names", ["a", "b"], "node_names"),
        ("dof_axes", b"\0" * 4, "dof_axes"),
        ("gm_node", 4, "gm_node"),
    ]
    for field, value, named in cases:
        payload = payload_of(frame)
        payload[field] = value
        with pytest.raises(ProtocolError) as err:
            codec.decode(reframe(frame, payload))
        assert err.value.field == named, (field, value, err.value)
    payload = payload_of(frame)
    payload["joints"][0]["dofs"] = [0, 2]
    with pytest.raises(ProtocolError) as err:
        codec.decode(reframe(frame, payload))
    assert err.value.field == "joints[0].dofs[1]"
    # Sending is validated the same way: a broken skeleton never leaves the daemon.
    msg = sample_skeleton()
    msg.dof_nodes = np.array([1, 7])
    with pytest.raises(ProtocolError, match="dof_nodes"):
        codec.encode(msg)


def test_sensors_and_status_errors():
    frame = codec.encode(sample_sensors())
    payload = payload_of(frame)
    payload["valid"] = b"\x01\x02\x00"
    with pytest.raises(ProtocolError) as err:
        codec.decode(reframe(frame, payload))
    assert err.value.field == "valid"
    payload = payload_of(frame)
    payload["orientations"] = struct.pack("<12f", *([float("nan")] * 12))
    with pytest.raises(ProtocolError) as err:  # NaN on a sensor flagged valid
        codec.decode(reframe(frame, payload))
    assert err.value.field == "orientations"

    frame = codec.encode(sample_status())
    payload = payload_of(frame)
    payload["devices"][1]["faults"] = {"lost_sync": "many"}
    with pytest.raises(ProtocolError) as err:
        codec.decode(reframe(frame, payload))
    assert err.value.field == "devices[1].faults.lost_sync"
    payload = payload_of(frame)
    del payload["daemon"]["late"]
    with pytest.raises(ProtocolError) as err:
        codec.decode(reframe(frame, payload))
    assert err.value.field == "daemon.late"


def test_oversized_frame_is_refused():
    with pytest.raises(ProtocolError) as err:
        codec.decode(b"status\0" + b"\0" * 100, max_size=50)
    assert err.value.field == "frame"


def test_encoder_refuses_wrong_shapes():
    msg = sample_posture()
    msg.gm_position = np.zeros(4)
    with pytest.raises(ProtocolError, match="gm_position"):
        codec.encode(msg)
    msg = sample_posture()
    msg.joints = np.zeros((5, 2))
    with pytest.raises(ProtocolError, match="joints"):
        codec.encode(msg)
    msg = sample_posture()
    msg.stamps.publish_ns = 2**64  # msgpack cannot carry it: refused with the field named
    with pytest.raises(ProtocolError, match=r"stamps\.publish_ns"):
        codec.encode(msg)
    msg = sample_sensors()
    msg.orientations = np.zeros((2, 4))
    with pytest.raises(ProtocolError, match="orientations"):
        codec.encode(msg)
    msg = sample_sensors()
    msg.orientations[0] = [0.5, 0.0, 0.0, 0.0]  # a valid sensor must carry a unit quaternion
    with pytest.raises(ProtocolError, match="orientations"):
        codec.encode(msg)
    msg = sample_posture()
    msg.actions[0].weight = 1.2
    with pytest.raises(ProtocolError, match=r"actions\[0\]\.weight"):
        codec.encode(msg)
    msg.actions[0].weight = 1.0 + 1e-12  # rounding slack is clipped, not refused
    assert codec.decode(codec.encode(msg)).message.actions[0].weight == 1.0


# --------------------------------------------------------------------------- properties

NAMES = st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True)
F32 = st.floats(allow_nan=False, allow_infinity=False, width=32)


@settings(max_examples=60, deadline=None)
@given(agent=NAMES, seq=st.integers(0, 2**64 - 1), dof=st.lists(F32, max_size=300),
       quaternion=st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
           lambda q: np.linalg.norm(q) > 0.1))
def test_posture_round_trip_property(agent, seq, dof, quaternion):
    q = np.array(quaternion) / np.linalg.norm(quaternion)
    msg = PostureMessage(agent=agent, seq=seq, skeleton_version=0, dof=np.array(dof, float),
                         gm_position=np.zeros(3), gm_quaternion=q)
    decoded = codec.decode(codec.encode(msg))
    assert decoded.name == agent and decoded.message.seq == seq
    np.testing.assert_array_equal(decoded.message.dof, np.array(dof, dtype=np.float32))


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_damaged_frames_raise_only_protocol_error(data):
    frame = bytearray(codec.encode(data.draw(st.sampled_from(
        [sample_posture(), sample_skeleton(), sample_sensors(), sample_status()]))))
    for _ in range(data.draw(st.integers(1, 6))):
        i = data.draw(st.integers(0, len(frame) - 1))
        frame[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(frame)))
    with contextlib.suppress(ProtocolError):  # the only acceptable failure
        codec.decode(bytes(frame[:cut]) if data.draw(st.booleans()) else bytes(frame))


@settings(max_examples=200, deadline=None)
@given(blob=st.binary(max_size=200))
def test_random_bytes_raise_only_protocol_error(blob):
    for frame in (blob, b"posture.alice\0" + blob, b"status\0" + blob):
        with contextlib.suppress(ProtocolError):
            codec.decode(frame)
