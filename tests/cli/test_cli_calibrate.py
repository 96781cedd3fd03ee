import json
import subprocess
import sys

from mocapd.mocap.calibration import Calibration

AXES = ["--tracker-axes", "+z,-x,-y", "--tracker-origin", "0,2,-0.8"]


def _run(*args, timeout=90):
    return subprocess.run([sys.executable, "-m", "mocapd", "calibrate", *args],
                          capture_output=True, text=True, timeout=timeout)


def test_calibrates_a_simulated_rig_and_saves_it(tmp_path):
    out = tmp_path / "cal.json"
    proc = _run("--device", "flock", "--simulate", "--out", str(out), "--countdown", "1",
                *AXES)
    assert proc.returncode == 0, proc.stderr
    assert "take the reference posture: 1" in proc.stderr and "stand still" in proc.stderr
    assert "collecting" in proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("calibrated 12 sensors")
    table = {line.split()[0]: line.split()[1:] for line in lines[2:14]}
    assert set(table) >= {"pelvis", "head", "l_forearm", "r_shank"}
    assert all(float(deg) < 1.0 for deg, _ in table.values())
    calibration = Calibration.load(out)
    assert calibration.segments[0] == "pelvis" and calibration.location_offset is not None
    assert json.loads(out.read_text())["format"] == "mocapd-calibration"


def test_bad_usage_exits_2(tmp_path):
    proc = _run("--device", "flock", "--out", str(tmp_path / "c.json"), "--countdown", "0")
    assert proc.returncode == 2 and "--port" in proc.stderr
    proc = _run("--device", "flock", "--simulate", "--out", str(tmp_path / "c.json"),
                "--placement", "nowhere.toml")
    assert proc.returncode == 2 and "nowhere.toml" in proc.stderr


def test_gives_up_when_the_performer_never_stands_still(tmp_path):
    # A still spread of 0 degrees cannot be met by a noisy rig: the timeout answers.
    proc = _run("--device", "flock", "--simulate", "--out", str(tmp_path / "c.json"),
                "--countdown", "0", "--still-deg", "0.0001", "--timeout", "2", *AXES)
    assert proc.returncode == 1 and "no still window" in proc.stderr
    assert not (tmp_path / "c.json").exists()
