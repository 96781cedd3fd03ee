"""The 128-DOF humanoid of the paper's Table 1, scaled to a body height.

Frames and rest posture (the live-mocap calibration posture): the world is right-handed
with Y up; at rest the humanoid stands upright facing +Z with its left side at +X, arms
hanging down the sides, palms facing the thighs, thumbs forward, fingers straight, feet
flat on the floor (y = 0) and parallel, pointing +Z. Every node frame is parallel to the
world frame in the rest posture and every rest DOF value is 0; the rest GM matrix is a
pure translation that puts the spine base at its height above the floor.

Each DOF rotates about a signed coordinate axis of its node so that a positive value is
the motion its name says (flexion, abduction, medial rotation, left bend...). Right-side
axes are the left ones mirrored through the sagittal plane (x kept, y and z negated).
Segment lengths follow Winter's anthropometric ratios ("Biomechanics and Motor Control
of Human Movement", segment lengths as fractions of height H).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mocapd.animation.skeleton import Skeleton, SkeletonBuilder

__all__ = ["HUMANOID_PARTS", "HUMANOID_SEGMENTS", "build_humanoid", "foot_contact_points"]

#: Table 1 of the paper: body part -> number of DOF.
HUMANOID_PARTS: dict[str, int] = {
    "HEAD": 3, "NECK": 6, "THORAX": 5, "ABDOMEN": 5, "PELVIS": 3,
    "L_U_ARM": 7, "R_U_ARM": 7, "L_L_ARM": 2, "R_L_ARM": 2, "L_FIST": 2, "R_FIST": 2,
    "L_HAND": 30, "R_HAND": 30, "L_THIGH": 6, "R_THIGH": 6, "L_LEG": 2, "R_LEG": 2,
    "L_FOOT": 4, "R_FOOT": 4,
}

#: Segment name -> the joint whose last node is that segment's frame.
HUMANOID_SEGMENTS: dict[str, str] = {
    "pelvis": "pelvis", "abdomen": "lumbar_upper", "thorax": "thoracic_upper",
    "neck": "neck_upper", "head": "skullbase",
    **{f"{s}_{seg}": f"{s}_{joint}" for s in ("l", "r") for seg, joint in (
        ("clavicle", "clavicle"), ("upper_arm", "shoulder"), ("forearm", "elbow"),
        ("hand", "wrist"), ("thigh", "hip"), ("shank", "knee"), ("foot", "ankle"),
        ("toes", "toes"),
    )},
}

# Fractions of body height H (Winter). Heights are above the floor at rest.
SPINE_BASE_HEIGHT = 0.560   # lumbosacral joint, where the GM node sits
HIP_HEIGHT = 0.530          # hip joint centre (greater trochanter level)
KNEE_HEIGHT = 0.285
ANKLE_HEIGHT = 0.039
SHOULDER_HEIGHT = 0.818
UPPER_ARM = 0.186           # shoulder -> elbow
FOREARM = 0.146             # elbow -> wrist
HAND = 0.108                # wrist -> middle fingertip
FOOT_LENGTH = 0.152
HEEL_BACK = 0.035           # heel behind the ankle
HIP_HALF_WIDTH = 0.050      # hip joint centre from the midline
SHOULDER_HALF_WIDTH = 0.125  # glenohumeral centre from the midline (biacromial 0.259)

_DEG = np.pi / 180.0

# (dof suffix, left-side axis, (min, max) degrees)
_Dofs = list[tuple[str, str, tuple[float, float]]]


def _mirror_axis(axis: str) -> str:
    """The right-side axis of a left-side one: x kept, y and z negated."""
    sign, letter = axis[0], axis[1]
    if letter == "x":
        return axis
    return ("-" if sign == "+" else "+") + letter


def _side_dofs(side: str, joint: str, dofs: _Dofs) -> list[tuple[str, str, tuple[float, float]]]:
    return [
        (f"{side}_{joint}_{suffix}" if suffix else f"{side}_{joint}",
         axis if side == "l" else _mirror_axis(axis), limits)
        for suffix, axis, limits in dofs
    ]


def _spine_dofs(joint: str, kinds: str, limits: dict[str, tuple[float, float]]) -> list:
    axes = {"flexion": "+x", "lateral_bend": "-z", "rotation": "+y"}
    return [(f"{joint}_{k}", axes[k], limits[k]) for k in kinds.split()]


def _rot_y_to(direction: np.ndarray) -> np.ndarray:
    """A 3x3 rotation taking +Y onto ``direction`` (unit)."""
    y = np.array([0.0, 1.0, 0.0])
    d = direction / np.linalg.norm(direction)
    v = np.cross(y, d)
    c = float(np.dot(y, d))
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k * (1.0 / (1.0 + c))


def _capsule(b: SkeletonBuilder, name: str, node: int, end: np.ndarray, radius: float) -> None:
    """A capsule from the node origin to ``end`` (node frame), hemispheres included."""
    end = np.asarray(end, dtype=float)
    length = float(np.linalg.norm(end))
    m = np.eye(4)
    m[:3, :3] = _rot_y_to(end)
    m[:3, 3] = end / 2.0
    b.add_geometry(name, "capsule", node, (radius, max(length - 2 * radius, 1e-4)), m)


def build_humanoid(height: float = 1.75) -> Skeleton:
    """The 128-DOF humanoid (19 body parts of Table 1) for a body ``height`` in metres."""
    h = float(height)
    if not np.isfinite(h) or not 0.3 <= h <= 3.0:
        raise ValueError(f"humanoid height must be between 0.3 and 3.0 m, got {height!r}")
    b = SkeletonBuilder("humanoid", version=1)
    b.declare_body_parts(list(HUMANOID_PARTS))
    b.extras["height"] = h
    rest_gm = np.eye(4)
    rest_gm[1, 3] = SPINE_BASE_HEIGHT * h
    b.rest_gm = rest_gm

    gm = b.add_gm("global_motion")
    b.add_segment("spine_base", gm)

    # Pelvis (sacroiliac) and legs hang from the spine base; the spine too (as H-Anim).
    b.add_joint("pelvis", gm, None, [
        ("pelvis_tilt", "+x", (-30, 30)), ("pelvis_obliquity", "+z", (-20, 20)),
        ("pelvis_rotation", "+y", (-40, 40)),
    ], "PELVIS", degrees=True)
    pelvis = b.joint_node("pelvis")
    drop = SPINE_BASE_HEIGHT - HIP_HEIGHT
    contacts: dict[str, Any] = {}
    for side, sx in (("l", 1.0), ("r", -1.0)):
        up = side.upper()
        b.add_joint(f"{side}_hip_girdle", pelvis,
                    [sx * 0.4 * HIP_HALF_WIDTH * h, -0.5 * drop * h, 0],
                    _side_dofs(side, "hip_girdle", [
                        ("elevation", "+z", (-10, 10)), ("protraction", "-y", (-10, 10))]),
                    f"{up}_THIGH", degrees=True)
        b.add_joint(f"{side}_hip", b.joint_node(f"{side}_hip_girdle"),
                    [sx * 0.6 * HIP_HALF_WIDTH * h, -0.5 * drop * h, 0],
                    _side_dofs(side, "hip", [
                        ("flexion", "-x", (-30, 125)), ("abduction", "+z", (-30, 50)),
                        ("medial_rotation", "-y", (-45, 45))]),
                    f"{up}_THIGH", degrees=True)
        b.add_joint(f"{side}_thigh_twist", b.joint_node(f"{side}_hip"),
                    [0, -(HIP_HEIGHT - KNEE_HEIGHT) * h, 0],
                    _side_dofs(side, "thigh_twist", [("", "-y", (-15, 15))]),
                    f"{up}_THIGH", degrees=True)
        b.add_joint(f"{side}_knee", b.joint_node(f"{side}_thigh_twist"), None,
                    _side_dofs(side, "knee", [
                        ("flexion", "+x", (0, 150)), ("medial_rotation", "-y", (-30, 30))]),
                    f"{up}_LEG", degrees=True)
        b.add_joint(f"{side}_ankle", b.joint_node(f"{side}_knee"),
                    [0, -(KNEE_HEIGHT - ANKLE_HEIGHT) * h, 0],
                    _side_dofs(side, "ankle", [
                        ("dorsiflexion", "-x", (-50, 25)), ("inversion", "-z", (-25, 35)),
                        ("adduction", "-y", (-25, 25))]),
                    f"{up}_FOOT", degrees=True)
        toes_offset = np.array([0.0, -0.7 * ANKLE_HEIGHT * h, (0.8 * FOOT_LENGTH - HEEL_BACK) * h])
        b.add_joint(f"{side}_toes", b.joint_node(f"{side}_ankle"), toes_offset,
                    _side_dofs(side, "toes", [("flexion", "+x", (-60, 40))]),
                    f"{up}_FOOT", degrees=True)
        toe_tip = np.array([0.0, -0.3 * ANKLE_HEIGHT * h, (0.2 * FOOT_LENGTH) * h])
        b.add_neutral(f"{side}_toes_tip", b.joint_node(f"{side}_toes"), toe_tip)
        contacts[f"{side}_foot"] = {
            "heel": [0.0, -ANKLE_HEIGHT * h, -HEEL_BACK * h],
            "toe": [0.0, -ANKLE_HEIGHT * h, float(toes_offset[2])],
        }
        contacts[f"{side}_toes"] = {"toe_tip": [0.0, float(toe_tip[1]), float(toe_tip[2])]}

    # Spine: lumbar (ABDOMEN), thoracic (THORAX), cervical (NECK), skull base (HEAD).
    b.add_joint("lumbar_lower", gm, None, _spine_dofs(
        "lumbar_lower", "flexion lateral_bend rotation",
        {"flexion": (-25, 40), "lateral_bend": (-20, 20), "rotation": (-15, 15)}),
        "ABDOMEN", degrees=True)
    b.add_joint("lumbar_upper", b.joint_node("lumbar_lower"), [0, 0.07 * h, 0], _spine_dofs(
        "lumbar_upper", "flexion lateral_bend",
        {"flexion": (-15, 30), "lateral_bend": (-15, 15)}), "ABDOMEN", degrees=True)
    b.add_joint("thoracic_lower", b.joint_node("lumbar_upper"), [0, 0.05 * h, 0], _spine_dofs(
        "thoracic_lower", "flexion lateral_bend rotation",
        {"flexion": (-15, 25), "lateral_bend": (-15, 15), "rotation": (-20, 20)}),
        "THORAX", degrees=True)
    b.add_joint("thoracic_upper", b.joint_node("thoracic_lower"), [0, 0.07 * h, 0], _spine_dofs(
        "thoracic_upper", "flexion rotation", {"flexion": (-10, 20), "rotation": (-15, 15)}),
        "THORAX", degrees=True)
    thorax = b.joint_node("thoracic_upper")
    b.add_joint("neck_lower", thorax, [0, 0.07 * h, 0], _spine_dofs(
        "neck_lower", "flexion lateral_bend rotation",
        {"flexion": (-35, 40), "lateral_bend": (-25, 25), "rotation": (-35, 35)}),
        "NECK", degrees=True)
    b.add_joint("neck_upper", b.joint_node("neck_lower"), [0, 0.035 * h, 0], _spine_dofs(
        "neck_upper", "flexion lateral_bend rotation",
        {"flexion": (-30, 30), "lateral_bend": (-20, 20), "rotation": (-35, 35)}),
        "NECK", degrees=True)
    b.add_joint("skullbase", b.joint_node("neck_upper"), [0, 0.035 * h, 0], [
        ("head_flexion", "+x", (-30, 30)), ("head_lateral_bend", "-z", (-20, 20)),
        ("head_rotation", "+y", (-40, 40))], "HEAD", degrees=True)
    skull = b.joint_node("skullbase")
    b.add_neutral("head_top", skull, [0, (1.0 - 0.89) * h, 0])

    # Arms hang from the upper thorax through the clavicles.
    clav_y = SHOULDER_HEIGHT - 0.013 - 0.75
    for side, sx in (("l", 1.0), ("r", -1.0)):
        up = side.upper()
        b.add_joint(f"{side}_clavicle", thorax, [sx * 0.02 * h, clav_y * h, 0.02 * h],
                    _side_dofs(side, "clavicle", [
                        ("elevation", "+z", (-10, 45)), ("protraction", "-y", (-20, 30)),
                        ("rotation", "-x", (-10, 45))]),
                    f"{up}_U_ARM", degrees=True)
        b.add_joint(f"{side}_shoulder", b.joint_node(f"{side}_clavicle"),
                    [sx * (SHOULDER_HALF_WIDTH - 0.02) * h, 0.013 * h, -0.02 * h],
                    _side_dofs(side, "shoulder", [
                        ("flexion", "-x", (-60, 180)), ("abduction", "+z", (-45, 180)),
                        ("medial_rotation", "-y", (-90, 90))]),
                    f"{up}_U_ARM", degrees=True)
        b.add_joint(f"{side}_arm_twist", b.joint_node(f"{side}_shoulder"), [0, -UPPER_ARM * h, 0],
                    _side_dofs(side, "arm_twist", [("", "-y", (-30, 30))]),
                    f"{up}_U_ARM", degrees=True)
        b.add_joint(f"{side}_elbow", b.joint_node(f"{side}_arm_twist"), None,
                    _side_dofs(side, "elbow", [
                        ("flexion", "-x", (0, 150)), ("pronation", "-y", (-90, 90))]),
                    f"{up}_L_ARM", degrees=True)
        b.add_joint(f"{side}_wrist", b.joint_node(f"{side}_elbow"), [0, -FOREARM * h, 0],
                    _side_dofs(side, "wrist", [
                        ("flexion", "-z", (-70, 80)), ("radial_deviation", "-x", (-35, 20))]),
                    f"{up}_FIST", degrees=True)
        _add_hand(b, side, sx, h)

    for name, joint in HUMANOID_SEGMENTS.items():
        b.add_segment(name, b.joint_node(joint))
    _add_geometry(b, h)
    b.extras["foot_contacts"] = contacts
    return b.build()


# (finger, z of its ray at the knuckles (fraction of H), length scale, cmc max degrees,
#  abduction axis on the left side: positive spreads away from the middle finger)
_FINGERS = (
    ("index", 0.018, 0.95, 5.0, "-x"),
    ("middle", 0.006, 1.00, 5.0, "-x"),
    ("ring", -0.006, 0.95, 15.0, "+x"),
    ("pinky", -0.016, 0.78, 25.0, "+x"),
)


def _add_hand(b: SkeletonBuilder, side: str, sx: float, h: float) -> None:
    """Thumb (6 DOF) and four fingers (6 DOF each): the 30 DOF of L_HAND / R_HAND."""
    part = f"{side.upper()}_HAND"
    wrist = b.joint_node(f"{side}_wrist")
    # Thumb: lies in front of the palm (+z), pointing down and forward.
    b.add_joint(f"{side}_thumb_cmc", wrist, [-sx * 0.004 * h, -0.012 * h, 0.014 * h],
                _side_dofs(side, "thumb_cmc", [
                    ("flexion", "+x", (-15, 50)), ("abduction", "-z", (-10, 70)),
                    ("rotation", "-y", (-20, 45))]), part, degrees=True)
    b.add_joint(f"{side}_thumb_mcp", b.joint_node(f"{side}_thumb_cmc"),
                [0, -0.022 * h, 0.010 * h],
                _side_dofs(side, "thumb_mcp", [
                    ("flexion", "+x", (-10, 60)), ("abduction", "-z", (-15, 15))]),
                part, degrees=True)
    b.add_joint(f"{side}_thumb_ip", b.joint_node(f"{side}_thumb_mcp"), [0, -0.017 * h, 0.004 * h],
                _side_dofs(side, "thumb_ip", [("flexion", "+x", (-20, 80))]), part, degrees=True)
    b.add_neutral(f"{side}_thumb_tip", b.joint_node(f"{side}_thumb_ip"), [0, -0.016 * h, 0.003 * h])
    for finger, z, scale, cmc_max, abd_axis in _FINGERS:
        b.add_joint(f"{side}_{finger}_cmc", wrist, [0, -0.012 * h, 0.6 * z * h],
                    _side_dofs(side, f"{finger}_cmc", [("flexion", "-z", (0, cmc_max))]),
                    part, degrees=True)
        b.add_joint(f"{side}_{finger}_mcp", b.joint_node(f"{side}_{finger}_cmc"),
                    [0, -0.038 * h * (0.5 + 0.5 * scale), 0.4 * z * h],
                    _side_dofs(side, f"{finger}_mcp", [
                        ("flexion", "-z", (-30, 90)), ("abduction", abd_axis, (-20, 20)),
                        ("rotation", "-y", (-10, 10))]), part, degrees=True)
        b.add_joint(f"{side}_{finger}_pip", b.joint_node(f"{side}_{finger}_mcp"),
                    [0, -0.025 * h * scale, 0],
                    _side_dofs(side, f"{finger}_pip", [("flexion", "-z", (0, 110))]),
                    part, degrees=True)
        b.add_joint(f"{side}_{finger}_dip", b.joint_node(f"{side}_{finger}_pip"),
                    [0, -0.016 * h * scale, 0],
                    _side_dofs(side, f"{finger}_dip", [("flexion", "-z", (0, 80))]),
                    part, degrees=True)
        b.add_neutral(f"{side}_{finger}_tip", b.joint_node(f"{side}_{finger}_dip"),
                      [0, -0.017 * h * scale, 0])


def _add_geometry(b: SkeletonBuilder, h: float) -> None:
    """Capsules on the limb segments, boxes on trunk, pelvis, hands and feet, a head sphere."""
    def node(name: str) -> int:
        return b.joint_node(name)

    def box(name: str, at: int, size: tuple[float, float, float], centre: list[float]) -> None:
        b.add_geometry(name, "box", at, [s * h for s in size], [c * h for c in centre])

    box("pelvis", node("pelvis"), (0.17, 0.07, 0.10), [0, -0.01, 0])
    box("abdomen", node("lumbar_upper"), (0.15, 0.05, 0.09), [0, 0.02, 0])
    box("thorax", node("thoracic_upper"), (0.18, 0.12, 0.10), [0, 0.0, 0])
    _capsule(b, "neck", node("neck_lower"), np.array([0, 0.07 * h, 0]), 0.025 * h)
    b.add_geometry("head", "sphere", node("skullbase"), [0.06 * h], [0, 0.055 * h, 0.01 * h])
    for side, sx in (("l", 1.0), ("r", -1.0)):
        _capsule(b, f"{side}_clavicle", node(f"{side}_clavicle"),
                 np.array([sx * (SHOULDER_HALF_WIDTH - 0.02) * h, 0.013 * h, -0.02 * h]),
                 0.012 * h)
        _capsule(b, f"{side}_upper_arm", node(f"{side}_shoulder"),
                 np.array([0, -UPPER_ARM * h, 0]), 0.025 * h)
        _capsule(b, f"{side}_forearm", node(f"{side}_elbow"),
                 np.array([0, -FOREARM * h, 0]), 0.02 * h)
        box(f"{side}_hand", node(f"{side}_wrist"), (0.02, 0.055, 0.05), [0, -0.03, 0.0])
        _capsule(b, f"{side}_thigh", node(f"{side}_hip"),
                 np.array([0, -(HIP_HEIGHT - KNEE_HEIGHT) * h, 0]), 0.035 * h)
        _capsule(b, f"{side}_shank", node(f"{side}_knee"),
                 np.array([0, -(KNEE_HEIGHT - ANKLE_HEIGHT) * h, 0]), 0.028 * h)
        toes_z = 0.8 * FOOT_LENGTH - HEEL_BACK
        box(f"{side}_foot", node(f"{side}_ankle"),
            (0.055, ANKLE_HEIGHT, toes_z + HEEL_BACK),
            [0, -ANKLE_HEIGHT / 2, (toes_z - HEEL_BACK) / 2])
        box(f"{side}_toes", node(f"{side}_toes"), (0.055, 0.3 * ANKLE_HEIGHT, 0.2 * FOOT_LENGTH),
            [0, -0.15 * ANKLE_HEIGHT, 0.1 * FOOT_LENGTH])


def foot_contact_points(skeleton: Skeleton) -> dict[str, dict[str, Any]]:
    """Virtual floor sensors of each foot (paper section 4.4).

    Returns ``{"l_foot": {"node": i, "heel": (3,), "toe": (3,)}, "l_toes": {"node": j,
    "toe_tip": (3,)}, "r_foot": ..., "r_toes": ...}``: points in the named node's frame,
    metres. ``heel`` is under the back of the heel, ``toe`` under the ball of the foot
    (below the toe joint), ``toe_tip`` the tip of the toes; all on the floor at rest.
    """
    contacts = skeleton.extras.get("foot_contacts")
    if not contacts:
        raise ValueError(f"{skeleton.name}: this skeleton has no foot contact points")
    out: dict[str, dict[str, Any]] = {}
    for segment, points in contacts.items():
        entry: dict[str, Any] = {"node": skeleton.segment_node(segment)}
        entry.update({k: np.asarray(v, dtype=float) for k, v in points.items()})
        out[segment] = entry
    return out
