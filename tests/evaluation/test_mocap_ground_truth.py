"""The acceptance of the live-mocap action: a known motion through each device family's
simulator and real driver (handshake and decoder), reconstructed within the issue's
bounds.

The simulators are stepped in-process on a virtual clock, so the figures do not depend
on the machine's load; each family's real transport has its own tests in
``tests/drivers``."""

import json
import subprocess
import sys

import pytest

from mocapd.evaluation.ground_truth import evaluate
from mocapd.evaluation.motions import warm_up
from mocapd.evaluation.rigs import default_placement

FAMILIES = ["flock", "fastrak", "liberty", "xsens-can", "hydra"]
#: Families whose sensors of one frame are measured at different instants (the live-mocap
#: action brings them to one time before solving).
SKEWED = {"fastrak"}


def _motion(skeleton, family):
    return warm_up(skeleton, seconds=3.5, still=1.0, still_trunk=family == "hydra")


@pytest.mark.parametrize("family", FAMILIES)
def test_noise_free_reconstruction_meets_the_bounds(skeleton, family):
    t, dof, gm = _motion(skeleton, family)
    report = evaluate(skeleton, t, dof, gm, family=family, placement=default_placement(family))
    assert report.frames > 60, report.table()
    sensed = [j for j in report.joints if j.sensed]
    expected = {"l_shoulder", "l_elbow"} if family == "hydra" else {
        "l_shoulder", "r_shoulder", "l_elbow", "r_elbow", "l_hip", "r_hip", "l_knee", "r_knee"}
    assert {j.name for j in sensed} == expected
    for joint in sensed:
        assert joint.rms_deg < 0.5, report.table()
    for name, (rms, _) in report.segments.items():
        assert rms < 0.5, f"{name}\n{report.table()}"
    assert (report.skew_ms > 5.0) == (family in SKEWED), report.table()
    if family in ("flock", "fastrak", "liberty"):
        # RMS like the joint angles (the largest error is in the table: a frame at a
        # corner of the motion, between two samples, can show a few millimetres).
        assert report.position_rms_mm < 2.0, report.table()
    else:  # orientation only, or no pelvis sensor
        assert report.position_rms_mm is None


def test_noise_is_reported_not_hidden(skeleton):
    t, dof, gm = _motion(skeleton, "flock")
    report = evaluate(skeleton, t, dof, gm, family="flock", position_noise_mm=2.0,
                      orientation_noise_deg=0.5)
    clean = evaluate(skeleton, t, dof, gm, family="flock")
    assert report.noise == {"position_mm": 2.0, "orientation_deg": 0.5}
    # Noise shows in the figures: segment errors grow to about the noise level.
    noisy = max(rms for rms, _ in report.segments.values())
    quiet = max(rms for rms, _ in clean.segments.values())
    assert noisy > 0.3 and quiet < 0.1
    assert report.position_rms_mm > clean.position_rms_mm


def test_eval_mocap_command(tmp_path):
    out = tmp_path / "eval.json"
    proc = subprocess.run(
        [sys.executable, "-m", "mocapd", "eval-mocap", "--device", "flock", "--seconds", "2",
         "--json", str(out), "--max-joint-rms", "0.5", "--max-position-mm", "2"],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    assert "l_elbow" in proc.stdout and "global position" in proc.stdout
    data = json.loads(out.read_text())
    assert data["family"] == "flock" and data["frames"] > 50
    bad = subprocess.run([sys.executable, "-m", "mocapd", "eval-mocap", "--motion",
                          str(tmp_path / "missing.bvh")], capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 2 and "missing.bvh" in bad.stderr


def test_eval_mocap_plays_a_bvh_made_by_animate(tmp_path, skeleton):
    from mocapd.io.bvh import write_bvh

    t, dof, gm = warm_up(skeleton, seconds=2.0, still=0.0)
    clip = tmp_path / "clip.bvh"
    write_bvh(clip, skeleton, dof, gm, float(t[1] - t[0]))
    proc = subprocess.run(
        [sys.executable, "-m", "mocapd", "eval-mocap", "--motion", str(clip), "--device",
         "liberty", "--max-joint-rms", "0.5", "--max-position-mm", "2"],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    assert proc.stdout.startswith("liberty: ")
