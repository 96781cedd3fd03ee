"""Live mocap stays continuous when a sensor drops out and comes back.

An arm raised through 90 degrees of abduction is the shoulder's gimbal lock: there the
Tait-Bryan flexion and medial rotation are only determined together, and a parent
segment held one frame back (its sensor lost while the trunk turns) swings them against
each other by tens of degrees while the arm's orientation moves by a fraction of one.
The Xsens wire-fault soak showed such a 36 degree posture step (docs/plausibility.md).
At the lock itself fresh readings need the same care: the first and third angles'
arctangents divide vanishing entries there, so the readings' rounding (or, exactly at
90 degrees, nothing at all) sets their split unless the solver keeps it continuous.
The virtual clock here is the frames' own times: no wall clock is read.
"""

import numpy as np
import pytest
from support.live_mocap import calibrated_live

from mocapd.drivers.frame import SensorFrame
from mocapd.evaluation.segment_poses import segment_poses
from mocapd.mocap.placement import load_profile

SEGMENTS = load_profile("default-12").segments
RATE = 50.0
#: A DOF may change between two postures by the motion's own step plus this, degrees.
MARGIN_DEG = 3.0
#: Postures from the rest posture of the calibration to the motion: not compared.
SETTLE = 4


def _motion(skeleton, frames, cross_at, offset_deg):
    """Rest, then the left shoulder's abduction rising 1 degree a frame through 90
    (``offset_deg`` short of it at frame ``cross_at``; 0 puts a frame exactly at the lock,
    where the readings alone leave flexion against rotation undetermined), medially
    rotated, while the trunk twists 1.3 degrees a frame."""
    dof = np.tile(skeleton.rest_dof, (frames, 1))
    k = np.arange(frames) - cross_at
    dof[:, skeleton.dof_index("l_shoulder_abduction")] = np.radians(90.0 - offset_deg + k)
    dof[:, skeleton.dof_index("l_shoulder_medial_rotation")] = np.radians(-17.0 + 0.3 * k)
    dof[:, skeleton.dof_index("l_shoulder_flexion")] = np.radians(5.0 + 0.2 * k)
    dof[:, skeleton.dof_index("thoracic_lower_rotation")] = np.radians(0.8 * k)
    dof[:, skeleton.dof_index("lumbar_lower_rotation")] = np.radians(0.5 * k)
    gm = np.tile(skeleton.rest_gm, (frames, 1, 1))
    return dof, gm


def _postures(skeleton, dof, gm, lost, rounding=None, **params):
    """Posture DOF per frame with the sensors of ``lost[i]`` invalid in frame i (the
    quaternions rounded to ``rounding`` as a tracker's words round them)."""
    agent, action = calibrated_live(skeleton, SEGMENTS)
    if params:
        action.set_params(**params)
    pos, quat = segment_poses(skeleton, dof, gm, SEGMENTS)
    if rounding is not None:
        quat = np.round(quat / rounding) * rounding
    out = []
    for i in range(len(dof)):
        valid = np.ones(len(SEGMENTS), dtype=bool)
        valid[[SEGMENTS.index(s) for s in lost.get(i, ())]] = False
        ns = int(1e9 + i * 1e9 / RATE)
        action.feed(SensorFrame("tracker", 100 + i, pos[i], quat[i], valid, ns))
        out.append(np.array(agent.update(ns * 1e-9).dof))
    return np.array(out)


def _largest_step_deg(postures):
    step = np.diff(postures, axis=0)
    step = (step + np.pi) % (2 * np.pi) - np.pi
    return float(np.degrees(np.abs(step).max()))


@pytest.mark.parametrize("offset_deg", [0.3, 1.5, 2.5, 3.7, -2.5])
def test_a_lost_trunk_sensor_at_the_shoulders_gimbal_lock_makes_no_posture_step(
        skeleton, offset_deg):
    frames, cross = 30, 15
    dof, gm = _motion(skeleton, frames, cross, offset_deg)
    motion = _largest_step_deg(dof)
    # (the first postures leave the rest posture of the calibration: skipped)
    clean = _postures(skeleton, dof, gm, {})[SETTLE:]
    assert _largest_step_deg(clean) <= motion + MARGIN_DEG
    for lost in (["thorax"], ["thorax", "abdomen"]):
        got = _postures(skeleton, dof, gm, {cross: lost})[SETTLE:]
        assert _largest_step_deg(got) <= motion + MARGIN_DEG, lost


def test_a_sensor_back_after_a_gap_continues_from_its_held_joint_values(skeleton):
    """The upper arm lost for 8 frames while the arm crosses 90 degrees of abduction and
    the trunk turns: its shoulder holds, then comes back without a step beyond the
    motion's own over the gap (the fade does the rest)."""
    frames, cross = 40, 20
    dof, gm = _motion(skeleton, frames, cross, 0.1)
    gap = range(cross - 7, cross + 1)
    got = _postures(skeleton, dof, gm, {i: ["l_upper_arm"] for i in gap})
    shoulder = [skeleton.dof_index(f"l_shoulder_{a}")
                for a in ("flexion", "abduction", "medial_rotation")]
    back = cross + 1
    step = np.degrees(np.abs(got[back, shoulder] - got[back - 1, shoulder]))
    motion = np.degrees(np.abs(dof[back, shoulder] - dof[gap.start - 1, shoulder]))
    assert (step <= motion + MARGIN_DEG).all(), (step, motion)
    # The fitted angles are right again once the arm is back and away from the lock.
    np.testing.assert_allclose(got[-1, shoulder], dof[-1, shoulder], atol=np.radians(0.5))


@pytest.mark.parametrize("rounding", [None, 2.0 ** -15])
@pytest.mark.parametrize("offset_deg", [0.0, 0.004, -0.01])
def test_fresh_readings_at_the_lock_itself_make_no_posture_step(skeleton, offset_deg,
                                                                rounding):
    """No sensor lost, but the arm passes through 90 degrees of abduction in a frame (or
    within 1e-4 rad of it), with exact readings or readings rounded as a tracker's 16-bit
    words are: there the first and third angles' arctangents divide vanishing entries.
    The default keeps their split continuous with the last posture; the exact
    decomposition (lock_resolution 0) swings them by up to 17 degrees."""
    frames, cross = 30, 15
    dof, gm = _motion(skeleton, frames, cross, offset_deg)
    motion = _largest_step_deg(dof)
    got = _postures(skeleton, dof, gm, {}, rounding)[SETTLE:]
    assert _largest_step_deg(got) <= motion + MARGIN_DEG
    shoulder = [skeleton.dof_index(f"l_shoulder_{a}")
                for a in ("flexion", "abduction", "medial_rotation")]
    np.testing.assert_allclose(got[cross - SETTLE, shoulder], dof[cross, shoulder],
                               atol=np.radians(0.5))
    exact = _postures(skeleton, dof, gm, {}, rounding, lock_resolution=0.0)[SETTLE:]
    if offset_deg == 0.0 or rounding is not None:
        assert _largest_step_deg(exact) > motion + MARGIN_DEG   # what the default prevents
