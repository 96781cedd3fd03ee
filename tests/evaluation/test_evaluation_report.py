"""The evaluation hides nothing: past its last frame the motion holds it (as the
simulators' performer does), every joint of the skeleton is listed with its status, and
a motion that moves what the placement cannot observe is warned about."""

import json

import numpy as np
import pytest

from mocapd.evaluation.ground_truth import STATUSES, evaluate
from mocapd.evaluation.motions import warm_up


@pytest.fixture(scope="module")
def cut_motion(skeleton):
    """The warm-up cut off while the arms swing at full speed."""
    t, dof, gm = warm_up(skeleton, seconds=3.0, still=1.0)
    keep = t <= 2.2
    speed = np.degrees(np.abs(dof[keep][-1] - dof[keep][-2]) / (t[1] - t[0])).max()
    assert speed > 50  # it ends while moving
    return t[keep], dof[keep], gm[keep]


def test_a_motion_that_ends_while_moving_holds_its_last_frame(skeleton, cut_motion):
    t, dof, gm = cut_motion
    reports = [evaluate(skeleton, t, dof, gm, family="flock", seed=seed, hold_s=0.4)
               for seed in (1, 2, 3)]
    worst = [r.worst_sensed_rms_deg() for r in reports]
    # The same figures however the run falls (mounts, phases), and small ones.
    assert max(worst) - min(worst) < 0.05, worst
    assert max(worst) < 0.2, reports[0].table()
    for report in reports:
        series = report.series
        after = series.times > t[-1] + 0.05
        assert after.sum() >= 10     # postures after the end were compared
        for name in ("l_shoulder", "r_elbow", "l_knee"):
            assert series.joints[name][after].max() < 0.05, report.table()


def test_every_joint_is_listed_with_its_status(skeleton):
    t, dof, gm = warm_up(skeleton, seconds=1.5, still=1.0)
    report = evaluate(skeleton, t, dof, gm, family="flock")
    names = [j.name for j in report.joints]
    assert names == [j.name for j in skeleton.joints]
    status = {j.name: j.status for j in report.joints}
    assert set(status.values()) <= set(STATUSES)
    for name in ("l_shoulder", "l_elbow", "r_hip", "r_knee"):
        assert status[name] == "sensed"
    for name in ("lumbar_lower", "thoracic_upper", "neck_lower", "skullbase"):
        assert status[name] == "shared"
    for name in ("pelvis", "l_clavicle", "r_arm_twist", "l_hip_girdle", "r_thigh_twist"):
        assert status[name] == "unobservable"
    for name in ("l_wrist", "r_ankle", "l_index_mcp"):
        assert status[name] == "uncovered"
    table = report.table()
    for name in names:
        assert any(line.startswith(name + " ") for line in table.splitlines()), name
    # The warm-up moves only what the placement observes: no warning.
    assert report.warnings == []
    data = json.loads(json.dumps(report.to_dict(series=True)))
    assert [j["name"] for j in data["joints"]] == names
    assert data["joints"][names.index("l_clavicle")]["status"] == "unobservable"
    assert len(data["series"]["joints"]["l_shoulder"]) == report.frames
    assert len(report.series.times) == report.frames


def test_a_motion_moving_the_clavicle_and_pelvis_is_warned_about(skeleton):
    t, dof, gm = warm_up(skeleton, seconds=1.5, still=1.0)
    dof = dof.copy()
    moving = np.clip((t - 1.2) / 0.5, 0.0, 1.0)
    for name, deg in (("l_clavicle_elevation", 25.0), ("pelvis_tilt", 10.0)):
        dof[:, skeleton.dof_index(name)] += np.radians(deg) * moving
    report = evaluate(skeleton, t, dof, gm, family="flock")
    clavicle = report.joint("l_clavicle")
    assert clavicle.status == "unobservable" and clavicle.moved_deg == pytest.approx(25, 0.01)
    # Its rotation went to the shoulder: the table shows it, and a warning says why.
    assert report.joint("l_shoulder").max_deg > 5.0
    text = " ".join(report.warnings)
    assert "l_clavicle (25.0 deg)" in text and "l_shoulder" in text
    assert "pelvis (10.0 deg)" in text and "Global Motion" in text
    assert "warning: the motion moves l_clavicle" in report.table()


def test_eval_mocap_lists_statuses_and_warns_on_stderr(tmp_path, skeleton):
    import subprocess
    import sys

    from mocapd.io.bvh import write_bvh

    t, dof, gm = warm_up(skeleton, seconds=1.0, still=0.0)
    dof = dof.copy()
    dof[:, skeleton.dof_index("r_clavicle_elevation")] += np.radians(20.0) * t / t[-1]
    clip = tmp_path / "shrug.bvh"
    write_bvh(clip, skeleton, dof, gm, float(t[1] - t[0]))
    out = tmp_path / "eval.json"
    proc = subprocess.run(
        [sys.executable, "-m", "mocapd", "eval-mocap", "--motion", str(clip), "--device",
         "liberty", "--json", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    rows = {line.split()[0]: line.split()[-1] for line in proc.stdout.splitlines()
            if line.split() and line.split()[-1] in STATUSES}
    assert rows["r_clavicle"] == "unobservable" and rows["r_shoulder"] == "sensed"
    assert len(rows) == len(skeleton.joints)
    assert "eval-mocap: warning: the motion moves r_clavicle" in proc.stderr
    data = json.loads(out.read_text())
    assert {j["name"]: j["status"] for j in data["joints"]}["r_clavicle"] == "unobservable"
    assert any("r_clavicle" in w for w in data["warnings"])
