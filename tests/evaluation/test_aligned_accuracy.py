"""Sensors aligned in time, measured against the true motion: every device family,
FASTRAK included (its stations are measured in turn, a cycle apart), reconstructs a fast
motion within 0.5 degree RMS at every sensed joint. On the virtual clock of the
in-process rigs, so the figures do not depend on the machine's load."""

import numpy as np
import pytest

from mocapd.evaluation.ground_truth import evaluate
from mocapd.evaluation.motions import warm_up
from mocapd.evaluation.rigs import FAMILIES, default_placement


def _fast_motion(skeleton, family):
    # The warm-up's arm swings and marching reach 400 deg/s at a DOF.
    t, dof, gm = warm_up(skeleton, seconds=3.5, still=1.0, still_trunk=family == "hydra")
    speed = np.degrees(np.abs(np.diff(dof, axis=0)) / np.diff(t)[:, None]).max()
    assert speed > 300
    return t, dof, gm


@pytest.mark.parametrize("family", FAMILIES)
def test_every_family_within_half_a_degree_of_the_true_motion(skeleton, family):
    t, dof, gm = _fast_motion(skeleton, family)
    report = evaluate(skeleton, t, dof, gm, family=family,
                      placement=default_placement(family))
    sensed = [j for j in report.joints if j.sensed]
    assert len(sensed) == (2 if family == "hydra" else 8), report.table()
    for joint in sensed:
        # Against the source motion itself (not against the device path).
        assert joint.rms_deg < 0.5, report.table()
    # The drivers' sample stamps agree with each other to a few milliseconds.
    assert report.stamp_spread_ms < 5.0, report.table()


def test_fastrak_needs_the_alignment(skeleton):
    """Without alignment the FASTRAK's stations, measured up to 25 ms apart within a unit
    and on three unsynchronised units, mix poses of different times."""
    t, dof, gm = _fast_motion(skeleton, "fastrak")
    off = evaluate(skeleton, t, dof, gm, family="fastrak", align="off")
    on = evaluate(skeleton, t, dof, gm, family="fastrak")
    assert off.skew_ms > 20.0 and on.skew_ms > 20.0     # the sensors are skewed either way
    assert off.worst_sensed_rms_deg() > 1.0, off.table()
    assert on.worst_sensed_rms_deg() < 0.5, on.table()
    assert "brought to one time" in on.table() and "alignment off" in off.table()


@pytest.mark.parametrize("family", ["fastrak", "liberty", "xsens-can"])
def test_stamps_from_the_device_survive_a_busy_host(skeleton, family):
    """A host that reads its ports (or CAN adapter) at random up to 60 ms late gets the
    records in bursts stamped with the read's time; the sample times come from the
    device's clock (cycle and frame counts, the MTi's SampleTime), so the posture stays
    as close to the motion, and no sample a read splits is lost."""
    t, dof, gm = _fast_motion(skeleton, family)
    report = evaluate(skeleton, t, dof, gm, family=family, host_delay_s=0.06)
    assert report.worst_sensed_rms_deg() < 0.5, report.table()
    assert abs(report.stamp_late_ms) < 5.0 and report.stamp_spread_ms < 5.0, report.table()
    assert report.faults == {}, report.table()
