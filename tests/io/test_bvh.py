
import numpy as np
import pytest
from support import DATA

from mocapd.animation.kinematics import forward_kinematics
from mocapd.animation.skeleton import SkeletonBuilder
from mocapd.io.bvh import (
    BvhError,
    JointMap,
    clip_to_posture_frames,
    load_joint_map,
    parse_bvh,
    read_bvh,
    write_bvh,
)
from mocapd.models.humanoid import build_humanoid
from mocapd.rotations import axis_angle_to_matrix, rigid_matrix, rotvec_to_matrix

CMU = DATA / "cmu_walk.bvh"
INCH = 0.0254

SMALL = """HIERARCHY
ROOT root
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Yrotation Xrotation Zrotation
  JOINT mid
  {
    OFFSET 0 10 0
    CHANNELS 6 Xposition Yposition Zposition Xrotation Zrotation Yrotation
    End Site
    {
      OFFSET 0 5 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.5
1 2 3 0 0 0 0 0 0 0 0 0
0 0 0 90 0 0 1 0 0 0 90 0
"""


@pytest.fixture(scope="module")
def human():
    return build_humanoid(1.75)


@pytest.fixture(scope="module")
def cmu():
    return read_bvh(CMU)


def test_reads_the_cmu_style_file(cmu):
    assert cmu.n_joints == 31 and cmu.n_frames == 48 and cmu.n_channels == 6 + 30 * 3
    assert cmu.frame_time == pytest.approx(1 / 30, abs=1e-6)
    assert cmu.joint_names[0] == "Hips" and cmu.parents[0] == -1
    assert cmu.channels[0] == ["Xposition", "Yposition", "Zposition",
                               "Zrotation", "Yrotation", "Xrotation"]
    assert all(ch == ["Zrotation", "Xrotation", "Yrotation"] for ch in cmu.channels[1:])
    leg = cmu.joint_index("LeftLeg")
    assert cmu.joint_names[cmu.parents[leg]] == "LeftUpLeg"
    np.testing.assert_allclose(cmu.offsets[leg], [0.6, -16.4, 0.0])
    assert sum(len(e) for e in cmu.end_sites) == 7
    np.testing.assert_allclose(cmu.end_sites[cmu.joint_index("Head")][0], [0, 6.5, 0.4])
    assert cmu.frames.shape == (48, 96)
    np.testing.assert_allclose(cmu.joint_values(0)[0, :3], [0.0, 37.1, 0.0])


def test_channel_semantics_with_six_channels_on_a_joint():
    clip = parse_bvh(SMALL)
    assert clip.channels[1][:3] == ["Xposition", "Yposition", "Zposition"]
    g = clip.global_transforms(scale=0.01)
    np.testing.assert_allclose(g[0, 0, :3, 3], [0.01, 0.02, 0.03])
    np.testing.assert_allclose(g[0, 1, :3, 3], [0.01, 0.12, 0.03])
    # frame 1: root yawed 90 degrees about Y; the joint moves 1 unit along the root's x
    # (which is world -z) and rolls 90 degrees about its Z (order X, Z, Y).
    ry = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), np.pi / 2)
    rz = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), np.pi / 2)
    np.testing.assert_allclose(g[1, 1, :3, :3], ry @ rz, atol=1e-12)
    np.testing.assert_allclose(g[1, 1, :3, 3], ry @ [0.01, 0.10, 0.0], atol=1e-12)


def test_crlf_tabs_and_extra_whitespace_read_the_same(cmu):
    text = CMU.read_text()
    messy = "\r\n".join("  \t" + line.replace(" ", " \t  ") + "   " for line in text.splitlines())
    messy = messy.replace("MOTION", "\r\n\r\nMOTION")
    clip = parse_bvh(messy + "\r\n\r\n", "messy.bvh")
    assert clip.joint_names == cmu.joint_names
    np.testing.assert_array_equal(clip.frames, cmu.frames)
    np.testing.assert_array_equal(clip.offsets, cmu.offsets)


def _broken(text: str, old: str, new: str) -> str:
    assert old in text
    return text.replace(old, new, 1)


@pytest.mark.parametrize("old, new, line, message", [
    ("HIERARCHY", "HIERARCY", 1, "expected 'HIERARCHY'"),
    ("OFFSET 0 10 0", "OFFSET 0 ten 0", 8, "expected a number"),
    ("Zposition Xrotation", "Zposition Wrotation", 9, "unknown channel 'Wrotation'"),
    ("    End Site\n", "    End Sight\n", 10, "End Site"),
    ("  }\n}\nMOTION", "  }\nMOTION", 15, "not closed"),
    ("Frames: 2", "Frames: 3", 20, "declares 3 frames, it holds 2"),
    ("Frame Time: 0.5", "Frame Time: -1", 18, "positive"),
    ("Frame Time: 0.5", "Frametime 0.5", 18, "Frame Time"),
    ("0 0 0 90 0 0 1 0 0 0 90 0", "0 0 0 90 0 0 1 0 0 0 90", 20, "expected 12 values, found 11"),
    ("1 2 3 0 0", "1 2 x 0 0", 19, "not a number: 'x'"),
    ("1 2 3 0 0", "1 2 nan 0 0", 19, "not finite"),
    ("CHANNELS 6 Xposition Yposition Zposition Yrotation", "CHANNELS six Xposition", 5,
     "expected a count"),
])
def test_broken_files_report_line_numbers(old, new, line, message):
    with pytest.raises(BvhError) as info:
        parse_bvh(_broken(SMALL, old, new), "broken.bvh")
    assert str(info.value).startswith(f"broken.bvh:{line}:"), str(info.value)
    assert message in str(info.value)


def test_missing_and_empty_files(tmp_path):
    with pytest.raises(BvhError, match="cannot read"):
        read_bvh(tmp_path / "absent.bvh")
    (tmp_path / "empty.bvh").write_text("")
    with pytest.raises(BvhError, match=r"empty\.bvh:1: empty file"):
        read_bvh(tmp_path / "empty.bvh")
    (tmp_path / "cut.bvh").write_text(SMALL[:120])
    with pytest.raises(BvhError, match=r"cut\.bvh:6: unexpected end of file"):
        read_bvh(tmp_path / "cut.bvh")


def test_humanoid_round_trip_is_exact(human, tmp_path):
    rng = np.random.default_rng(4)
    lo, hi = human.dof_limits.T
    dof = rng.uniform(lo, hi, (6, human.n_dof))
    gm = rigid_matrix(rotvec_to_matrix(rng.normal(size=(6, 3))), rng.normal(size=(6, 3)))
    path = tmp_path / "human.bvh"
    write_bvh(path, human, dof, gm, 1 / 60)
    clip = read_bvh(path)
    assert clip.joint_names[0] == "global_motion" and len(clip.joint_names) == 1 + len(human.joints)
    assert clip.frame_time == pytest.approx(1 / 60, rel=1e-10)
    # what other BVH tools expect: centimetres, 6 root channels, 3 on every joint
    assert all(len(c) == 3 for c in clip.channels[1:]) and len(clip.channels[0]) == 6
    shoulder = clip.joint_index("l_shoulder")
    np.testing.assert_allclose(np.linalg.norm(clip.offsets[shoulder]),
                               np.linalg.norm(human.local_offsets[
                                   human.node_index("l_shoulder_flexion"), :3, 3]) * 100)
    back_dof, back_gm = clip_to_posture_frames(clip, human)
    np.testing.assert_allclose(back_dof, dof, atol=1e-9)
    np.testing.assert_allclose(back_gm, gm, atol=1e-9)
    # the file's own FK agrees with ours at every joint
    g_clip = clip.global_transforms(scale=0.01)
    g_ours = forward_kinematics(human, dof, gm)
    np.testing.assert_allclose(g_clip[:, shoulder], g_ours[:, human.joint("l_shoulder").node],
                               atol=1e-9)


def test_writing_metres_with_unit_scale(human, tmp_path):
    dof = np.zeros((1, human.n_dof))
    path = tmp_path / "m.bvh"
    write_bvh(path, human, dof, human.rest_gm, 0.01, unit_scale=1.0)
    clip = read_bvh(path)
    _, gm = clip_to_posture_frames(clip, human, scale=1.0)
    np.testing.assert_allclose(gm[0], human.rest_gm, atol=1e-12)


def test_write_refuses_what_bvh_cannot_hold(human, tmp_path):
    b = SkeletonBuilder("odd")
    root = b.add_gm()
    b.add_joint("j", root, rigid_matrix(rotvec_to_matrix([0, 0.3, 0]), [0, 1, 0]),
                [("j1", "x", (-1, 1))], "P")
    with pytest.raises(BvhError, match="rotate"):
        write_bvh(tmp_path / "odd.bvh", b.build(), np.zeros((1, 1)), np.eye(4), 0.1)
    with pytest.raises(ValueError, match="positive"):
        write_bvh(tmp_path / "x.bvh", human, np.zeros((1, 128)), np.eye(4), 0.0)
    with pytest.raises(ValueError, match="finite"):
        write_bvh(tmp_path / "x.bvh", human, np.full((1, 128), np.nan), np.eye(4), 0.1)


def test_foreign_clip_without_map_is_refused_with_names(cmu, human):
    with pytest.raises(BvhError) as info:
        clip_to_posture_frames(cmu, human)
    text = str(info.value)
    for name in ("Hips", "LeftUpLeg", "LowerBack"):
        assert name in text
    assert "joint map" in text


def _direction(a, b):
    v = b - a
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_cmu_clip_with_the_map_loads_and_plays(cmu, human):
    dof, gm = clip_to_posture_frames(cmu, human, "cmu", scale=INCH)
    assert dof.shape == (48, 128) and gm.shape == (48, 4, 4)
    assert np.all(np.isfinite(dof)) and np.all(np.isfinite(gm))
    lo, hi = human.dof_limits.T
    assert np.all(dof >= lo - 1e-12) and np.all(dof <= hi + 1e-12)
    # every limb segment points where the clip's does
    ours = forward_kinematics(human, dof, gm)
    theirs = cmu.global_transforms(INCH)
    for fa, fb, ja, jb in [
        ("LeftArm", "LeftForeArm", "l_shoulder", "l_elbow"),
        ("RightForeArm", "RightHand", "r_elbow", "r_wrist"),
        ("LeftUpLeg", "LeftLeg", "l_hip", "l_knee"),
        ("RightLeg", "RightFoot", "r_knee", "r_ankle"),
        ("Spine", "Spine1", "thoracic_lower", "thoracic_upper"),
    ]:
        d_theirs = _direction(theirs[:, cmu.joint_index(fa), :3, 3],
                              theirs[:, cmu.joint_index(fb), :3, 3])
        d_ours = _direction(ours[:, human.joint(ja).node, :3, 3],
                            ours[:, human.joint(jb).node, :3, 3])
        assert np.einsum("fi,fi->f", d_theirs, d_ours).min() > 0.999, fa
    # the elbow's flexion is the clip's forearm angle (forward about -Y in the T-pose)
    forearm = cmu.joint_values(cmu.joint_index("LeftForeArm"))[:, 2]
    np.testing.assert_allclose(np.degrees(dof[:, human.dof_index("l_elbow_flexion")]),
                               -forearm, atol=1e-6)
    # the root keeps walking forward, at the humanoid's spine-base height on average
    assert gm[-1, 2, 3] > gm[0, 2, 3] + 0.4
    assert np.mean(gm[:, 1, 3]) == pytest.approx(human.rest_gm[1, 3], rel=0.05)


def test_scale_without_height_fit(cmu, human):
    _, gm = clip_to_posture_frames(cmu, human, "cmu", scale=INCH, fit_height=False)
    np.testing.assert_allclose(gm[:, :3, 3], cmu.joint_values(0)[:, :3] * INCH)


def test_joint_map_errors_name_file_and_key(tmp_path, cmu, human):
    bad = tmp_path / "bad.toml"
    bad.write_text('root = "Hips"\n[joints]\nLeftArm = 3\n')
    with pytest.raises(BvhError, match=r"bad\.toml: key 'joints\.LeftArm'"):
        load_joint_map(bad)
    bad.write_text('[joints]\nLeftArm = "l_shoulder"\n')
    with pytest.raises(BvhError, match=r"bad\.toml: missing key 'root'"):
        load_joint_map(bad)
    bad.write_text('root = "Hips"\njoints = [\n')
    with pytest.raises(BvhError, match=r"bad\.toml: invalid TOML"):
        load_joint_map(bad)
    with pytest.raises(BvhError, match="shipped: cmu"):
        load_joint_map("no-such-map")
    wrong = JointMap("wrong", "Hips", {"LeftArm": "l_elbo"})
    with pytest.raises(BvhError, match="l_elbo"):
        clip_to_posture_frames(cmu, human, wrong)
    twice = JointMap("twice", "Hips", {"LeftArm": "l_elbow", "LeftForeArm": "l_elbow"})
    with pytest.raises(BvhError, match="both map to l_elbow"):
        clip_to_posture_frames(cmu, human, twice)
    with pytest.raises(BvhError, match="root joint 'Pelvis'"):
        clip_to_posture_frames(cmu, human, {"__root__": "Pelvis", "LeftArm": "l_shoulder"})


def test_shipped_cmu_map(human):
    jmap = load_joint_map("cmu")
    assert jmap.root == "Hips"
    assert all(human.has_joint(h) for h in jmap.joints.values())
    assert {"LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase", "Spine1", "Neck", "Head",
            "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand"} <= set(jmap.joints)


def test_names_with_spaces_lowercase_channels_and_two_roots():
    text = """HIERARCHY
ROOT Character 1:Hips {
OFFSET 0 0 0
CHANNELS 3 xposition yposition zposition
JOINT Left Arm
{ OFFSET 1 0 0 CHANNELS 3 zrotation XROTATION Yrotation }
}
ROOT prop
{
OFFSET 0 0 0
CHANNELS 6 Xposition Yposition Zposition Xrotation Yrotation Zrotation
}
MOTION
Frames:   1
Frame   Time:	0.04
1 2 3 90 0 0 4 5 6 0 0 0
"""
    clip = parse_bvh(text)
    assert clip.joint_names == ["Character 1:Hips", "Left Arm", "prop"]
    assert list(clip.parents) == [-1, 0, -1]
    assert clip.channels[1] == ["Zrotation", "Xrotation", "Yrotation"]
    g = clip.global_transforms()
    np.testing.assert_allclose(g[0, 1, :3, 3], [2, 2, 3])
    np.testing.assert_allclose(g[0, 2, :3, 3], [4, 5, 6])
    np.testing.assert_allclose(g[0, 1, :3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
