"""Live mocap carries a sensor lost for a short gap on its recent motion (``carry``).

A FASTRAK's right-leg stations lost for a frame or two while the knee marched on held
the knee for the whole gap; the first fresh readings then moved it by the motion of the
gap in one posture (docs/plausibility.md#the-posture-margin). Carried, the sensor is
extrapolated from its last two readings to each frame's time, so the step at its return
is about one frame's motion. Beyond ``align_bound`` it is held and faded as before. The
virtual clock here is the frames' own times: no wall clock is read.
"""

import numpy as np
import pytest
from support.live_mocap import calibrated_live

from mocapd.drivers.frame import SensorFrame
from mocapd.evaluation.segment_poses import segment_poses
from mocapd.mocap.placement import load_profile

SEGMENTS = load_profile("default-12").segments
RATE = 30.0
KNEE_DEG_PER_FRAME = 4.0
HIP_DEG_PER_FRAME = 2.0
LEG = ("r_thigh", "r_shank")


def _motion(skeleton, frames):
    """Rest, then the right knee and hip flexing steadily from frame 5 on."""
    dof = np.tile(skeleton.rest_dof, (frames, 1))
    k = np.maximum(np.arange(frames) - 5, 0)
    dof[:, skeleton.dof_index("r_knee_flexion")] = np.radians(10.0 + KNEE_DEG_PER_FRAME * k)
    dof[:, skeleton.dof_index("r_hip_flexion")] = np.radians(5.0 + HIP_DEG_PER_FRAME * k)
    gm = np.tile(skeleton.rest_gm, (frames, 1, 1))
    return dof, gm


def _postures(skeleton, dof, gm, lost, **params):
    """Posture DOF per frame with the sensors ``LEG`` invalid in the frames ``lost``;
    and the action's lost sensors per frame."""
    agent, action = calibrated_live(skeleton, SEGMENTS, **params)
    pos, quat = segment_poses(skeleton, dof, gm, SEGMENTS)
    all_valid = np.ones(len(SEGMENTS), dtype=bool)
    out, flagged = [], []
    for i in range(len(dof)):
        valid = all_valid.copy()
        if i in lost:
            valid[[SEGMENTS.index(s) for s in LEG]] = False
        ns = int(1e9 + i * 1e9 / RATE)
        action.feed(SensorFrame("tracker", 100 + i, pos[i], quat[i], valid, ns))
        out.append(np.array(agent.update(ns * 1e-9).dof))
        flagged.append(list(action.flags.get("lost_sensors", ())))
    return np.array(out), flagged


def _step_deg(postures, i):
    step = postures[i] - postures[i - 1]
    step = (step + np.pi) % (2 * np.pi) - np.pi
    return float(np.degrees(np.abs(step).max()))


@pytest.mark.parametrize("gap", [1, 2])
def test_a_leg_lost_for_a_short_gap_comes_back_with_one_frames_step(skeleton, gap):
    frames, start = 24, 12
    dof, gm = _motion(skeleton, frames)
    lost = set(range(start, start + gap))
    back = start + gap
    got, flagged = _postures(skeleton, dof, gm, lost)
    # carried: never lost, the knee moving on through the gap
    assert all(not f for f in flagged[start:back + 1])
    knee = skeleton.dof_index("r_knee_flexion")
    for i in range(start, back + 1):
        assert _step_deg(got, i) <= KNEE_DEG_PER_FRAME + 1.0, i
        assert abs(np.degrees(got[i, knee] - dof[i, knee])) < 1.0, i
    # off: the hold, then (the fade aside) the motion of the whole gap in one step
    held, flagged = _postures(skeleton, dof, gm, lost, carry=False)
    assert flagged[start] == list(LEG)
    assert _step_deg(held, back) >= gap * KNEE_DEG_PER_FRAME + 2.0


def test_a_leg_lost_beyond_the_bound_is_held_and_faded(skeleton):
    """Lost for longer than ``align_bound`` (0.1 s: three frames at 30 Hz), the sensors
    are lost as before: flagged, their joints held from the last carried posture."""
    frames, start, gap = 24, 12, 5
    dof, gm = _motion(skeleton, frames)
    got, flagged = _postures(skeleton, dof, gm, set(range(start, start + gap)))
    assert not flagged[start] and not flagged[start + 1]
    assert flagged[start + 3] == list(LEG)
    knee = skeleton.dof_index("r_knee_flexion")
    assert got[start + 4, knee] == got[start + 3, knee]
