"""The bones field (schema 1.1): local bone rotations that rebuild the daemon's joints.

Against a running daemon over loopback ZeroMQ: the world positions a client rebuilds with
``mocapd.protocol.forward_kinematics`` from a posture's bone quaternions and the skeleton
message's bone tree equal the joint positions the daemon publishes beside them, to
1e-5 m, over a moving clip; ``set_bones`` switches the field on, to a subset, and off.
"""

from __future__ import annotations

import numpy as np
import pytest
from support import wait_until
from support.moving_clip import moving_clip_config

from mocapd.daemon.config import parse_config
from mocapd.daemon.service import Service
from mocapd.io.retarget_bones import BoneStream
from mocapd.models.humanoid import build_humanoid
from mocapd.protocol import (
    ControlClient,
    ControlError,
    PostureMessage,
    ProtocolError,
    SkeletonMessage,
    Subscriber,
    codec,
    forward_kinematics,
)
from mocapd.tomlsource import TomlError

BOX = """
[[agents]]
name = "box"
[agents.skeleton]
type = "object"
object = "box"
"""


def _config(publish_bones: bool = True, agent_bones: str = ""):
    return parse_config(moving_clip_config(
        daemon=f"publish_bones = {str(publish_bones).lower()}", agent=agent_bones, after=BOX))


def _postures(sub: Subscriber, count: int, want) -> list:
    got = []

    def enough() -> bool:
        msg = sub.recv(timeout=0.2)
        if msg is not None and msg.kind == "posture" and msg.skeleton is not None and want(msg):
            got.append(msg)
        return len(got) >= count
    assert wait_until(enough, timeout=60), f"only {len(got)} postures of {count}"
    return got


def _worst(msgs) -> float:
    worst = 0.0
    for msg in msgs:
        skeleton, posture = msg.skeleton, msg.body
        rebuilt = forward_kinematics(skeleton, posture)
        indices = np.arange(skeleton.bones.n_bones) if posture.bone_indices is None else (
            posture.bone_indices)
        own = posture.joints[skeleton.bones.nodes[indices]]
        worst = max(worst, float(np.abs(rebuilt - own).max()))
    return worst


def test_world_joints_rebuilt_from_the_bones_equal_the_daemons(tmp_path):
    with Service(_config()) as svc, Subscriber(svc.endpoints["publish"], agents=["alice"],
                                               keep_all=True) as sub:
        msgs = _postures(sub, 90, lambda m: m.body.bones is not None)
    skeleton = msgs[0].skeleton
    assert skeleton.bones.n_bones == 69  # the GM root and the humanoid's 68 joints
    assert skeleton.bones.names[0] == "global_motion" and "r_elbow" in skeleton.bones.names
    # the clip moves: the right wrist travels, the body turns
    wrist = skeleton.bones.names.index("r_wrist")
    track = np.array([m.body.joints[skeleton.bones.nodes[wrist]] for m in msgs])
    assert np.ptp(track, axis=0).max() > 0.1
    assert _worst(msgs) < 1e-5


def test_set_bones_switches_the_field_on_to_a_subset_and_off():
    with Service(_config(publish_bones=False)) as svc, \
            ControlClient(svc.endpoints["control"]) as ctl, \
            Subscriber(svc.endpoints["publish"], agents=["alice"], keep_all=True) as sub:
        _postures(sub, 3, lambda m: m.body.bones is None)  # off by default here
        reply = ctl.request("set_bones", agent="alice", enabled=True,
                            bones=["r_wrist", "l_ankle"])
        # the subset is closed under ancestry, so that FK stays exact
        assert reply["bones"][0] == "global_motion" and "r_elbow" in reply["bones"]
        assert "r_wrist" in reply["bones"] and "l_toes" not in reply["bones"]
        msgs = _postures(sub, 20, lambda m: m.body.bone_indices is not None)
        assert [msgs[0].skeleton.bones.names[i] for i in msgs[0].body.bone_indices] == (
            reply["bones"])
        assert _worst(msgs) < 1e-5
        assert ctl.request("set_bones", agent="alice", enabled=True)["bones"][0] == (
            "global_motion")
        _postures(sub, 5, lambda m: m.body.bones is not None
                  and m.body.bone_indices is None)
        ctl.request("set_bones", agent="alice", enabled=False)
        _postures(sub, 5, lambda m: m.body.bones is None)
        with pytest.raises(ControlError, match="no bone 'tail'"):
            ctl.request("set_bones", agent="alice", enabled=True, bones=["tail"])
        # an object agent has bones too: its root and its joints (the box's lid hinge)
        box = svc.agent("box").skeleton
        assert ctl.request("set_bones", agent="box", enabled=True)["bones"] == [
            box.node_names[0], *(j.name for j in box.joints)]
        with pytest.raises(ControlError, match="carol"):
            ctl.request("set_bones", agent="carol", enabled=True)
        with pytest.raises(ControlError, match="enabled"):
            ctl.request("set_bones", agent="alice", enabled="yes")
        assert svc.loop.stats.agent_errors == 0


def test_bones_in_the_config_per_agent_and_located_errors():
    config = _config(publish_bones=False, agent_bones='bones = ["l_wrist"]')
    assert config.agents[0].bones == ["l_wrist"]
    with pytest.raises(TomlError, match=r"bones.*no bone 'wing'"):
        _config(agent_bones='bones = ["wing"]')
    with pytest.raises(TomlError, match=r"bones.*true, false or a list"):
        _config(agent_bones='bones = 3')
    with pytest.raises(TomlError, match=r"bones.*true, false or a list"):
        _config(agent_bones='bones = []')
    assert _config(publish_bones=True, agent_bones="bones = false").agents[0].bones is False
    rig = _config(agent_bones='bones_target = "unity"\nbones = ["LeftHand"]').agents[0]
    assert rig.bones_target == "unity" and rig.bones == ["LeftHand"]
    with pytest.raises(TomlError, match=r"bones.*no bone 'l_wrist' in the rig"):
        _config(agent_bones='bones_target = "unity"\nbones = ["l_wrist"]')
    with pytest.raises(TomlError, match=r"bones_target.*no rig map 'nope'"):
        _config(agent_bones='bones_target = "nope"')


def test_a_configured_target_rig_is_published_from_the_start():
    config = _config(publish_bones=False,
                     agent_bones='bones_target = "unity"\nbones = ["LeftHand"]')
    with Service(config) as svc, Subscriber(svc.endpoints["publish"], agents=["alice"],
                                            keep_all=True) as sub:
        msgs = _postures(sub, 3, lambda m: m.body.bones is not None)
    tree = msgs[0].skeleton.bones
    assert tree.rig == "unity" and msgs[0].body.bones_rig == "unity"
    sent = [tree.names[i] for i in msgs[0].body.bone_indices]
    assert sent == ["Hips", "Spine", "Chest", "UpperChest", "LeftShoulder", "LeftUpperArm",
                    "LeftLowerArm", "LeftHand"]
    assert forward_kinematics(msgs[0].skeleton, msgs[0].body).shape == (8, 3)


def test_old_clients_ignore_the_field_and_the_codec_refuses_bad_bones():
    skeleton = build_humanoid()
    stream = BoneStream(skeleton)
    dof = skeleton.rest_dof + 0.1
    root, quats = stream.compute(dof, skeleton.rest_gm)
    message = PostureMessage("alice", 1, 0, dof, skeleton.rest_gm[:3, 3],
                             np.array([1.0, 0.0, 0.0, 0.0]), bones=quats, bones_root=root)
    payload = message.to_payload()
    assert payload["v"] == [1, 1] and payload["n_bones"] == 69
    decoded = codec.decode(codec.encode(message)).message
    np.testing.assert_allclose(decoded.bones, quats, atol=1e-7)
    # a 1.0 reader knows none of the new keys: the same posture without them
    old = {k: v for k, v in payload.items() if k not in ("n_bones", "bones", "bones_root")}
    plain = PostureMessage.from_payload(old)
    assert plain.bones is None and np.array_equal(plain.dof, decoded.dof)
    bad = dict(payload, bones=b"\x00" * (69 * 16))  # zero quaternions
    with pytest.raises(ProtocolError, match="bones: quaternion is not of unit length"):
        PostureMessage.from_payload(bad)
    with pytest.raises(ProtocolError, match="bones_root"):
        PostureMessage.from_payload({k: v for k, v in payload.items() if k != "bones_root"})
    # the skeleton message lists the bone tree once
    sk = SkeletonMessage.from_payload(
        SkeletonMessage.from_skeleton(skeleton, "alice", bones=stream.layout).to_payload())
    assert sk.bones.names == list(stream.layout.names)
    assert forward_kinematics(sk, decoded).shape == (69, 3)


def _angle_deg(u: np.ndarray, v: np.ndarray) -> float:
    cos = float(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def test_bones_on_a_target_rig_point_where_the_daemons_joints_do():
    """set_bones with a target: the skeleton message lists the rig's tree (rest offsets),
    the postures carry the rig's local rotations; rebuilt with forward_kinematics every
    rig bone points from its joint to its first child's within 1 degree of the daemon's
    joints (lengths are the rig's rest lengths), the root sits on the GM node."""
    with Service(_config(publish_bones=False)) as svc, \
            ControlClient(svc.endpoints["control"]) as ctl, \
            Subscriber(svc.endpoints["publish"], agents=["alice"], keep_all=True) as sub:
        reply = ctl.request("set_bones", agent="alice", enabled=True, target="mixamo")
        assert reply["target"] == "mixamo" and reply["bones"][0] == "mixamorig:Hips"
        msgs = _postures(sub, 40, lambda m: m.body.bones_rig == "mixamo"
                         and m.skeleton.bones.rig == "mixamo")
        with pytest.raises(ControlError, match=r"target: no rig map 'nope'"):
            ctl.request("set_bones", agent="alice", enabled=True, target="nope")
        ctl.request("set_bones", agent="alice", enabled=True)  # back to its own bones
        native = _postures(sub, 5, lambda m: m.body.bones is not None
                           and m.body.bones_rig is None and m.skeleton.bones.rig is None)
    tree = msgs[0].skeleton.bones
    assert tree.names[:2] == ["mixamorig:Hips", "mixamorig:Spine"]
    children = {p: i for i, p in reversed(list(enumerate(tree.parents))) if p >= 0}
    worst = 0.0
    for msg in msgs:
        rebuilt = forward_kinematics(msg.skeleton, msg.body)
        own = msg.body.joints[tree.nodes]
        np.testing.assert_allclose(rebuilt[0], own[0], atol=1e-5)
        for bone, child in children.items():
            if np.linalg.norm(tree.offsets[child]) < 1e-6:
                continue  # a zero-length bone has no direction
            worst = max(worst, _angle_deg(rebuilt[child] - rebuilt[bone], own[child] - own[bone]))
    assert worst < 1.0
    # a posture read against a skeleton message of other bones is refused, not misread
    with pytest.raises(ProtocolError, match="bones_rig"):
        forward_kinematics(native[0].skeleton, msgs[0].body)
    assert _worst(native) < 1e-5
