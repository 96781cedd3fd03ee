"""Outbound retargeting: every shipped rig map carries the humanoid's bone directions.

A known motion (every DOF moving within its limits, the body walking and turning) is
written as BVH of each target rig, read back with the BVH reader, and each mapped bone's
direction (from its joint to its first child joint, or to its End Site for a leaf) is
compared with the humanoid's own, computed by the humanoid's forward kinematics.
"""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.animation.kinematics import forward_kinematics
from mocapd.io.bvh import BvhError, clip_to_posture_frames, read_bvh
from mocapd.io.retarget import (
    Retargeter,
    RigBone,
    RigMap,
    load_rig_map,
    save_rig_map,
    shipped_rigs,
    write_bvh_target,
)
from mocapd.models.humanoid import build_humanoid
from mocapd.rotations import axis_angle_to_matrix

FRAMES = 40


@pytest.fixture(scope="module")
def humanoid():
    return build_humanoid()


@pytest.fixture(scope="module")
def motion(humanoid):
    """(dof, gm): every DOF swings over half its range, the GM walks and turns."""
    s = humanoid
    t = np.linspace(0.0, 2.0, FRAMES)[:, None]
    rng = np.random.default_rng(7)
    lo, hi = s.dof_limits[:, 0], s.dof_limits[:, 1]
    centre = np.clip(s.rest_dof, lo, hi)
    swing = 0.25 * (hi - lo) * np.sin(2 * np.pi * rng.uniform(0.3, 1.5, s.n_dof) * t
                                      + rng.uniform(0, 2 * np.pi, s.n_dof))
    dof = np.clip(centre + swing, lo, hi)
    gm = np.broadcast_to(s.rest_gm, (FRAMES, 4, 4)).copy()
    gm[:, :3, :3] = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), 0.8 * t[:, 0])
    gm[:, 0, 3] += 0.6 * t[:, 0]
    gm[:, 2, 3] += 0.2 * np.sin(t[:, 0])
    return dof, gm


def _angles_deg(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    cos = np.sum(u * v, axis=-1) / (np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _source_directions(rt: Retargeter, nodes: np.ndarray) -> dict[str, np.ndarray]:
    """Per target bone the humanoid's direction, from the humanoid's own FK."""
    lay = rt.layout
    world = nodes[:, lay.nodes]  # (F, B, 4, 4)
    out = {}
    for t, name in enumerate(rt.names):
        src = rt.sources[t]
        child = rt.first_child[t]
        if child >= 0:
            out[name] = world[:, rt.sources[child], :3, 3] - world[:, src, :3, 3]
            continue
        # a leaf of the rig: towards the mean of the humanoid bone's children and ends
        points = [world[:, c, :3, 3] for c in np.nonzero(lay.parents == src)[0]]
        points += [world[:, src, :3, 3] + world[:, src, :3, :3] @ e for e in lay.end_sites[src]]
        if points:
            out[name] = np.mean(points, axis=0) - world[:, src, :3, 3]
    return out


def _bvh_directions(clip, rt: Retargeter) -> dict[str, np.ndarray]:
    g = clip.global_transforms(0.01)
    out = {}
    for t, name in enumerate(rt.names):
        j = clip.joint_index(name)
        child = rt.first_child[t]
        if child >= 0:
            out[name] = g[:, clip.joint_index(rt.names[child]), :3, 3] - g[:, j, :3, 3]
        elif clip.end_sites[j]:
            out[name] = g[:, j, :3, :3] @ (clip.end_sites[j][0] * 0.01)
    return out


def test_the_four_rigs_are_shipped():
    assert {"mixamo", "unity", "unreal", "cmu"} <= set(shipped_rigs())


@pytest.mark.parametrize("rig_name", ["mixamo", "unity", "unreal", "cmu"])
def test_bone_directions_survive_the_round_trip_within_one_degree(rig_name, humanoid, motion,
                                                                  tmp_path):
    dof, gm = motion
    rig = load_rig_map(rig_name)
    path = tmp_path / f"{rig_name}.bvh"
    write_bvh_target(path, humanoid, dof, gm, 1 / 30, rig)
    clip = read_bvh(path)
    assert clip.joint_names == [b.name for b in rig.bones]
    rt = Retargeter(humanoid, rig)
    source = _source_directions(rt, forward_kinematics(humanoid, dof, gm))
    target = _bvh_directions(clip, rt)
    checked = 0
    for name, s_dir in source.items():
        child = rt.first_child[rt.names.index(name)]
        if child >= 0 and np.linalg.norm(rt.offsets[child]) < 1e-9:
            continue  # a zero-length bone (co-located joints) has no direction
        assert name in target, f"{rig_name}: {name} has no direction in the BVH"
        worst = _angles_deg(s_dir, target[name]).max()
        assert worst < 1.0, f"{rig_name}: {name} is off by {worst:.3f} degrees"
        checked += 1
    assert checked >= 0.9 * len(rig.bones)
    # the root (whose first child sits on it) follows the humanoid's GM node: place and turn
    root = clip.global_transforms(0.01)[:, 0]
    np.testing.assert_allclose(root[:, :3, 3], forward_kinematics(humanoid, dof, gm)[:, 0, :3, 3],
                               atol=1e-6)
    np.testing.assert_allclose(root[:, :3, :3], gm[:, :3, :3], atol=1e-6)


@pytest.mark.parametrize("rig_name,arm_angle", [("mixamo", 0.0), ("unity", 0.0),
                                                ("cmu", 0.0), ("unreal", -45.0)])
def test_the_rest_pose_is_the_rigs(rig_name, arm_angle, humanoid):
    """A T-pose (arms horizontal) for Mixamo, Unity and CMU, an A-pose for Unreal."""
    rig = load_rig_map(rig_name)
    rt = Retargeter(humanoid, rig)
    upper = {"mixamo": "mixamorig:LeftArm", "unity": "LeftUpperArm", "cmu": "LeftArm",
             "unreal": "upperarm_l"}[rig_name]
    t = rt.names.index(upper)
    arm = rt.rest_positions[rt.first_child[t]] - rt.rest_positions[t]
    elevation = np.degrees(np.arctan2(arm[1], arm[0]))
    assert arm[0] > 0  # the left arm points to +X
    assert abs(elevation - arm_angle) < 1e-6


def test_cmu_both_ways_outbound_then_the_inbound_joint_map(humanoid, motion, tmp_path):
    """The outbound CMU file read back through the inbound map (joint_maps/cmu.toml).

    CMU's hierarchy lacks some of the humanoid's joints: twist joints in the upper arm
    and thigh, a pelvis apart from the hips (the inbound map drives the GM from Hips),
    the hip girdles (LHipJoint has no counterpart inbound) and lumbar_upper. Inbound, a
    missing joint's rotation lands on its neighbours within their limits, so this motion
    keeps the first three still; lumbar_upper's bend is spread over the back (1 degree).
    Every other bone comes back within 0.01 degree.
    """
    dof, gm = motion
    dof = dof.copy()
    for joint in ("pelvis", "l_hip_girdle", "r_hip_girdle", "l_arm_twist", "r_arm_twist",
                  "l_thigh_twist", "r_thigh_twist"):
        dof[:, humanoid.joint(joint).dofs] = humanoid.rest_dof[humanoid.joint(joint).dofs]
    path = tmp_path / "cmu.bvh"
    write_bvh_target(path, humanoid, dof, gm, 1 / 30, "cmu")
    dof2, gm2 = clip_to_posture_frames(read_bvh(path), humanoid, "cmu", fit_height=False)
    a, b = forward_kinematics(humanoid, dof, gm), forward_kinematics(humanoid, dof2, gm2)
    pairs = {("l_shoulder", "l_elbow"): 0.01, ("r_shoulder", "r_elbow"): 0.01,
             ("l_hip", "l_knee"): 0.01, ("r_hip", "r_knee"): 0.01,
             ("lumbar_lower", "thoracic_lower"): 1.0, ("thoracic_upper", "neck_lower"): 1.0,
             ("l_elbow", "l_wrist"): 0.01, ("l_knee", "l_ankle"): 0.01,
             ("r_elbow", "r_wrist"): 0.01, ("r_ankle", "r_toes"): 0.01}
    for (j0, j1), tolerance in pairs.items():
        n0, n1 = humanoid.joint(j0).node, humanoid.joint(j1).node
        worst = _angles_deg(a[:, n1, :3, 3] - a[:, n0, :3, 3],
                            b[:, n1, :3, 3] - b[:, n0, :3, 3]).max()
        assert worst < tolerance, f"{j0}->{j1}: {worst:.3f} degrees"


def test_a_user_map_saved_and_loaded_back_is_equal(tmp_path, humanoid, motion):
    rig = RigMap("mine", (
        RigBone("Root", None, "global_motion"),
        RigBone("Back", "Root", "thoracic_lower"),
        RigBone("ArmL", "Back", "l_shoulder", (0.0, 0.0, 1.0), 90.0),
        RigBone("HandL", "ArmL", "l_wrist"),
    ), "a tiny rig")
    path = tmp_path / "mine.toml"
    save_rig_map(rig, path)
    again = load_rig_map(path)
    assert again == rig
    save_rig_map(load_rig_map("mixamo"), tmp_path / "mixamo.toml")
    assert load_rig_map(tmp_path / "mixamo.toml") == load_rig_map("mixamo")
    dof, gm = motion
    write_bvh_target(tmp_path / "mine.bvh", humanoid, dof, gm, 1 / 30, path)
    assert read_bvh(tmp_path / "mine.bvh").joint_names == ["Root", "Back", "ArmL", "HandL"]


@pytest.mark.parametrize("text,message", [
    ('name = "x"\n', "missing \\[\\[bones\\]\\]"),
    ('[[bones]]\nname = "A"\nsource = "global_motion"\n[[bones]]\nname = "B"\n'
     'parent = "Z"\nsource = "l_elbow"\n', "bones\\[1\\].parent: 'Z' is not a bone listed"),
    ('[[bones]]\nname = "A"\nsource = "global_motion"\nrest_angle = "ninety"\n',
     "bones\\[0\\].rest_angle"),
    ('colour = 1\n[[bones]]\nname = "A"\nsource = "global_motion"\n', "unknown key 'colour'"),
])
def test_a_bad_map_is_refused_with_the_file_and_key(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(BvhError, match=message):
        load_rig_map(path)


def test_a_map_naming_an_unknown_humanoid_bone_is_refused(tmp_path, humanoid):
    path = tmp_path / "bad.toml"
    path.write_text('[[bones]]\nname = "A"\nsource = "tail"\n')
    with pytest.raises(BvhError, match="no bone 'tail'"):
        Retargeter(humanoid, load_rig_map(path))
    with pytest.raises(BvhError, match=r"no rig map 'nope'.*shipped: .*mixamo"):
        load_rig_map("nope")


def test_record_bvh_target_writes_the_rig_and_its_directions(humanoid, motion, tmp_path):
    """``mocapd record-bvh --target mixamo``: the recorder streams the rig's BVH."""
    from mocapd.io.posture_recording import PostureRecorder
    from mocapd.protocol import PostureMessage, SkeletonMessage
    from mocapd.protocol.schema import Stamps
    from mocapd.rotations import matrix_to_quat

    dof, gm = motion
    out = tmp_path / "take.bvh"
    recorder = PostureRecorder(out, "alice", rate=30.0, target=load_rig_map("mixamo"))
    recorder.feed_skeleton(SkeletonMessage.from_skeleton(humanoid, "alice"))
    for i in range(FRAMES):
        recorder.feed_posture(PostureMessage(
            "alice", i, int(humanoid.version), dof[i].astype(np.float32), gm[i, :3, 3],
            matrix_to_quat(gm[i, :3, :3]), stamps=Stamps(sample_ns=i * 33_333_333)))
    assert recorder.close().frames == FRAMES
    clip = read_bvh(out)
    rt = Retargeter(humanoid, load_rig_map("mixamo"))
    assert clip.joint_names == rt.names
    # the postures went through float32 on the wire: compare with what was sent
    sent_dof = dof.astype(np.float32).astype(np.float64)
    source = _source_directions(rt, forward_kinematics(humanoid, sent_dof, gm))
    target = _bvh_directions(clip, rt)
    for name in ("mixamorig:LeftForeArm", "mixamorig:RightUpLeg", "mixamorig:Spine1",
                 "mixamorig:LeftHandIndex2"):
        assert _angles_deg(source[name], target[name]).max() < 1.0


def test_record_bvh_refuses_an_unknown_target_in_one_line(tmp_path, capsys):
    from mocapd.cli.main import main

    assert main(["record-bvh", str(tmp_path / "x.bvh"), "--agent", "alice",
                 "--target", "nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) <= 2 and "--target: no rig map 'nope'" in err[0]


def test_animate_target_writes_the_scenario_on_the_rig(tmp_path, capsys):
    from mocapd.cli.main import main

    out = tmp_path / "demo.bvh"
    assert main(["animate", "demo", "--bvh", str(out), "--target", "unity", "--duration",
                 "0.5", "--quiet"]) == 0
    clip = read_bvh(out)
    assert clip.joint_names == [b.name for b in load_rig_map("unity").bones]
    assert clip.n_frames > 10 and np.ptp(clip.frames, axis=0).max() > 0.0
    assert main(["animate", "demo", "--bvh", str(tmp_path / "x.bvh"), "--target",
                 "nope"]) == 2
    assert "--target: no rig map 'nope'" in capsys.readouterr().err
    assert main(["animate", "demo", "--jsonl", str(tmp_path / "x.jsonl"), "--target",
                 "unity"]) == 2
    assert "--target needs --bvh" in capsys.readouterr().err
