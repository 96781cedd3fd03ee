"""Procedural performer motions: what a virtual performer does in tests, demos, captures.

:func:`warm_up` is a studio warm-up in place: the performer first stands still in the
reference posture (the calibration window), then marches on the spot with an opposite
arm swing, raises the arms sideways over the head, twists and bends the trunk, looks
around and squats, each phase blending into the next with cubic ramps. It moves only
DOF a 12-sensor suit can observe (no twist shared by two joints about one axis), so a
reconstruction can be compared joint by joint with the motion itself. Positions stay
within a metre of where the performer stood, inside a magnetic tracker's range.
"""

from __future__ import annotations

import numpy as np

from mocapd.animation.skeleton import Skeleton
from mocapd.rotations import axis_angle_to_matrix

_DEG = np.pi / 180.0


def _ramp(t: np.ndarray, start: float, end: float, fade: float = 0.8) -> np.ndarray:
    """1 between ``start`` and ``end``, cubic fades of ``fade`` s at both ends, else 0."""
    up = np.clip((t - start) / fade, 0.0, 1.0)
    down = np.clip((end - t) / fade, 0.0, 1.0)
    s = np.minimum(up, down)
    return s * s * (3 - 2 * s)


def warm_up(skeleton: Skeleton, seconds: float = 20.0, rate: float = 120.0,
            still: float = 2.0, still_trunk: bool = False
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(times (F,), dof (F, n_dof), gm (F, 4, 4))`` of the warm-up (see module doc).

    ``still`` seconds of the reference posture come first; ``seconds`` of motion follow.
    With ``still_trunk`` the pelvis, spine and head keep their rest orientation (the
    body may still bob and sway), for rigs that sense the limbs only.
    """
    t = np.arange(0.0, still + seconds, 1.0 / rate)
    tau = np.maximum(t - still, 0.0)
    dof = np.tile(np.asarray(skeleton.rest_dof, dtype=float), (len(t), 1))
    gm = np.tile(np.asarray(skeleton.rest_gm, dtype=float), (len(t), 1, 1))

    def add(name: str, values: np.ndarray) -> None:
        i = skeleton.dof_index(name)
        lo, hi = skeleton.dof_limits[i]
        dof[:, i] = np.clip(dof[:, i] + values, lo + 1e-6, hi - 1e-6)

    phases = seconds / 5.0
    march = _ramp(tau, 0.0, 1.2 * phases) * (t > still)
    raise_ = _ramp(tau, 1.0 * phases, 2.2 * phases) * (t > still)
    twist = _ramp(tau, 2.0 * phases, 3.2 * phases) * (t > still)
    look = _ramp(tau, 2.8 * phases, 4.0 * phases) * (t > still)
    squat = _ramp(tau, 3.8 * phases, 5.0 * phases) * (t > still)
    step = 2 * np.pi * 0.9 * tau            # marching cadence: 0.9 strides per second
    for side in ("l", "r"):
        lift = np.maximum(0.0, np.sin(step + (0 if side == "l" else np.pi)))
        add(f"{side}_hip_flexion", march * 55 * _DEG * lift + squat * 70 * _DEG *
            (0.5 - 0.5 * np.cos(2 * np.pi * 0.4 * tau)))
        add(f"{side}_knee_flexion", march * 80 * _DEG * lift + squat * 100 * _DEG *
            (0.5 - 0.5 * np.cos(2 * np.pi * 0.4 * tau)))
        add(f"{side}_hip_abduction", squat * 10 * _DEG + twist * 4 * _DEG * np.sin(tau))
        add(f"{side}_hip_medial_rotation", march * 6 * _DEG * np.sin(step))
        add(f"{side}_knee_medial_rotation", march * 5 * _DEG * lift)
        swing = np.sin(step + (np.pi if side == "l" else 0.0))
        add(f"{side}_shoulder_flexion", march * 35 * _DEG * swing + squat * 70 * _DEG)
        add(f"{side}_elbow_flexion", march * (25 + 20 * np.maximum(swing, 0)) * _DEG
            + raise_ * 15 * _DEG + squat * 20 * _DEG)
        arms_up = 0.5 - 0.5 * np.cos(2 * np.pi * 0.35 * tau)
        add(f"{side}_shoulder_abduction", raise_ * 150 * _DEG * arms_up)
        add(f"{side}_shoulder_medial_rotation", raise_ * -30 * _DEG * arms_up
            + twist * 20 * _DEG * np.sin(1.3 * tau))
        add(f"{side}_elbow_pronation", raise_ * 40 * _DEG * arms_up
            + march * 10 * _DEG * swing)
    if still_trunk:
        twist = look = squat = np.zeros_like(t)
    trunk = 2 * np.pi * 0.3 * tau
    for joint, share in (("lumbar_lower", 0.5), ("thoracic_lower", 0.5)):
        add(f"{joint}_rotation", twist * 20 * share * _DEG * np.sin(trunk))
        add(f"{joint}_lateral_bend", twist * 15 * share * _DEG * np.sin(trunk + 1.0))
        add(f"{joint}_flexion", twist * 25 * share * _DEG * (0.5 - 0.5 * np.cos(trunk))
            + squat * 20 * share * _DEG)
    for joint in ("lumbar_upper", "thoracic_upper"):
        add(f"{joint}_flexion", twist * 5 * _DEG * (0.5 - 0.5 * np.cos(trunk)))
    gaze = 2 * np.pi * 0.25 * tau
    for joint, share in (("neck_lower", 0.4), ("neck_upper", 0.3), ("head", 0.3)):
        prefix = "head" if joint == "head" else joint
        add(f"{prefix}_rotation", look * 60 * share * _DEG * np.sin(gaze)
            + march * 5 * share * _DEG * np.sin(step / 2))
        add(f"{prefix}_flexion", look * 30 * share * _DEG * np.sin(2 * gaze + 0.5))
        add(f"{prefix}_lateral_bend", look * 10 * share * _DEG * np.sin(gaze + 2.0))

    # The body: bob with the steps, sink in the squat, sway and turn a little.
    height = gm[:, 1, 3].copy()
    sink = squat * 0.25 * skeleton.rest_gm[1, 3] * (0.5 - 0.5 * np.cos(2 * np.pi * 0.4 * tau))
    gm[:, 1, 3] = height + march * 0.02 * np.abs(np.sin(step)) - sink
    gm[:, 0, 3] += 0.05 * np.sin(2 * np.pi * 0.1 * tau) * (t > still)
    gm[:, 2, 3] += 0.08 * np.sin(2 * np.pi * 0.07 * tau) * (t > still) + squat * -0.1 * (
        0.5 - 0.5 * np.cos(2 * np.pi * 0.4 * tau))
    yaw = (0.35 * np.sin(2 * np.pi * 0.05 * tau) + twist * 0.15 * np.sin(trunk)) * (t > still)
    if still_trunk:
        yaw = np.zeros_like(t)
    pitch = squat * 25 * _DEG * (0.5 - 0.5 * np.cos(2 * np.pi * 0.4 * tau))
    gm[:, :3, :3] = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), yaw) @ axis_angle_to_matrix(
        np.array([1.0, 0.0, 0.0]), pitch)
    return t, dof, gm
