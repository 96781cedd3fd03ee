"""Retargeting a CMU-style clip whose shoulder joints sit away from the spine with a
horizontal bone (as in many real files): every bone keeps its direction.

Such a layout makes the arm's rotation, read on the humanoid shoulder's three axes, fall
on the set of angles its limits cut (full flexion with a 90 degree twist) unless the
other, equivalent set is taken; the arms were then 12 degrees off on every frame, the
rest frame included.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from support import DATA

from mocapd.animation.kinematics import forward_kinematics
from mocapd.io.bvh import clip_to_posture_frames, parse_bvh

#: (clip bone from, to; humanoid joint from, to)
BONES = {
    "arms": [("LeftArm", "LeftForeArm", "l_shoulder", "l_elbow"),
             ("LeftForeArm", "LeftHand", "l_elbow", "l_wrist"),
             ("RightArm", "RightForeArm", "r_shoulder", "r_elbow"),
             ("RightForeArm", "RightHand", "r_elbow", "r_wrist")],
    "legs": [("LeftUpLeg", "LeftLeg", "l_hip", "l_knee"),
             ("LeftLeg", "LeftFoot", "l_knee", "l_ankle"),
             ("RightUpLeg", "RightLeg", "r_hip", "r_knee"),
             ("RightLeg", "RightFoot", "r_knee", "r_ankle")],
    "spine": [("LowerBack", "Spine", "lumbar_lower", "thoracic_lower"),
              ("Spine", "Spine1", "thoracic_lower", "thoracic_upper")],
}


def _with_offset(text: str, joint: str, offset: tuple[float, float, float]) -> str:
    pattern = re.compile(rf"(JOINT {joint}\s*\{{\s*OFFSET)\s+\S+\s+\S+\s+\S+")
    out, n = pattern.subn(lambda m: m.group(1) + " " + " ".join(f"{v:.6f}" for v in offset),
                          text, count=1)
    assert n == 1, joint
    return out


@pytest.fixture(scope="module")
def shoulder_clip():
    """The CMU walk with the shoulder joints 2.2 units up and out from the spine and a
    horizontal shoulder bone, plus a rest (T-pose) first frame."""
    text = (DATA / "cmu_walk.bvh").read_text()
    text = _with_offset(text, "LeftShoulder", (1.2, 1.8, -0.3))
    text = _with_offset(text, "LeftArm", (5.8, 0.0, 0.0))
    text = _with_offset(text, "RightShoulder", (-1.2, 1.8, -0.3))
    text = _with_offset(text, "RightArm", (-5.8, 0.0, 0.0))
    clip = parse_bvh(text, "shoulders.bvh")
    clip.frames[0, 3:] = 0.0  # the rest frame: every joint rotation zero
    return clip


def _worst_angles(clip, skeleton) -> dict[str, float]:
    dof, gm = clip_to_posture_frames(clip, skeleton, "cmu")
    clip_global = clip.global_transforms(0.01)
    worst = dict.fromkeys(BONES, 0.0)
    for f in range(clip.n_frames):
        human = forward_kinematics(skeleton, dof[f], gm[f])[:, :3, 3]
        for group, bones in BONES.items():
            for a, b, ha, hb in bones:
                v = clip_global[f, clip.joint_index(b), :3, 3] - \
                    clip_global[f, clip.joint_index(a), :3, 3]
                start = skeleton.joint(ha).node
                end = int(skeleton.dof_node[skeleton.joint(hb).dofs[0]])
                u = human[end] - human[start]
                cos = np.dot(u, v) / (np.linalg.norm(u) * np.linalg.norm(v))
                worst[group] = max(worst[group], float(np.degrees(np.arccos(min(1.0, cos)))))
    return worst


def test_bone_directions_survive_an_offset_shoulder_with_a_horizontal_bone(shoulder_clip,
                                                                          humanoid):
    worst = _worst_angles(shoulder_clip, humanoid)
    assert worst["arms"] < 1.0, worst
    assert worst["legs"] < 1.0, worst
    assert worst["spine"] < 1.0, worst


def test_the_rest_frame_is_a_t_pose_on_the_humanoid(shoulder_clip, humanoid):
    dof, gm = clip_to_posture_frames(shoulder_clip, humanoid, "cmu")
    joints = forward_kinematics(humanoid, dof[0], gm[0])[:, :3, 3]
    for side in ("l", "r"):
        shoulder = joints[humanoid.joint(f"{side}_shoulder").node]
        wrist = joints[int(humanoid.dof_node[humanoid.joint(f"{side}_wrist").dofs[0]])]
        arm = (wrist - shoulder) / np.linalg.norm(wrist - shoulder)
        assert abs(arm[1]) < np.sin(np.radians(1.0)), f"{side} arm not horizontal: {arm}"
