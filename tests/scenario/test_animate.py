"""``mocapd animate`` end to end, as a user runs it (a subprocess)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mocapd.io.bvh import clip_to_posture_frames, read_bvh
from mocapd.models.humanoid import build_humanoid

RATE = 50

SCENARIO = """\
version = 1
duration = 2.5

[[agents]]
name = "ann"

[[agents.actions]]
name = "arm"
kind = "oscillate"
parts = ["L_U_ARM", "L_L_ARM"]
amplitude = 0.2
offset = 0.4

[[agents.actions]]
name = "elbow"
kind = "oscillate"
parts = ["L_L_ARM"]
amplitude = 0.3
offset = 1.0
frequency = 2.0

[[timeline]]
time = 0.0
action = "arm"
command = "start"
duration = 0.0

[[timeline]]
time = 1.0
action = "elbow"
command = "start"
duration = 0.5
priority = 1
"""


def _line(text: str, needle: str, occurrence: int = 1) -> int:
    found = [n for n, line in enumerate(text.splitlines(), 1) if needle in line]
    return found[occurrence - 1]


def _animate(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mocapd", "animate", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("animate")
    (folder / "scene.toml").write_text(SCENARIO)
    done = _animate("scene.toml", "--rate", str(RATE), "--bvh", "out.bvh", "--jsonl",
                    "out.jsonl", cwd=folder)
    return folder, done


@pytest.fixture(scope="module")
def lines(run):
    folder, _ = run
    return [json.loads(line) for line in (folder / "out.jsonl").read_text().splitlines()]


def test_exit_code_and_summary(run):
    _, done = run
    assert done.returncode == 0, done.stderr
    assert "126 frames at 50 Hz" in done.stderr
    assert "elbow (oscillate): 1.020 s to 2.500 s, peak weight 1.00" in done.stderr
    assert "out.jsonl (126 lines + header)" in done.stderr and "out.bvh (126 frames)" in \
        done.stderr
    assert done.stdout == ""


def test_jsonl_header_and_frames(lines):
    header, frames = lines[0], lines[1:]
    assert header["type"] == "header" and header["format"] == "mocapd-postures"
    assert header["agent"] == "ann" and header["n_dof"] == 128 == len(header["dof_names"])
    assert header["actions"] == {"arm": "oscillate", "elbow": "oscillate"}
    assert len(frames) == 126
    assert [f["frame"] for f in frames] == list(range(126))
    np.testing.assert_allclose([f["t"] for f in frames], np.arange(126) / RATE)
    for f in frames:
        assert f["type"] == "frame" and len(f["dof"]) == 128
        gm = np.array(f["gm"])
        assert gm.shape == (4, 4) and gm[3].tolist() == [0, 0, 0, 1]


def test_weights_follow_the_timeline(lines):
    frames = lines[1:]
    t = np.array([f["t"] for f in frames])
    elbow = np.array([f["weights"]["elbow"]["weight"] for f in frames])
    arm = np.array([f["weights"]["arm"]["weight"] for f in frames])
    assert np.all(elbow[t <= 1.0 + 1e-9] == 0.0)  # 0 up to its start...
    assert np.all(np.abs(elbow[t >= 1.5 + 1e-9] - 1.0) < 1e-12)  # ... 1 after its transition
    rising = elbow[(t > 1.0 + 1e-9) & (t < 1.5 - 1e-9)]
    assert np.all((rising > 0) & (rising < 1)) and np.all(np.diff(rising) > 0)
    assert np.all(arm == 1.0)  # it keeps L_U_ARM fully: its largest weight stays 1
    states = [f["weights"]["elbow"]["state"] for f in frames]
    assert states[0] == "created" and states[-1] == "active"
    # per-part weights appear once the takeover makes the arm's weights differ
    for f, time in zip(frames, t, strict=True):
        parts = f["weights"]["arm"].get("parts")
        if time <= 1.0 + 1e-9:
            assert parts is None
        elif time >= 1.5 + 1e-9:
            assert parts == {"L_U_ARM": 1.0, "L_L_ARM": pytest.approx(0.0, abs=1e-12)}
    assert "parts" not in frames[-1]["weights"]["elbow"]  # uniform: scalar only


def test_jsonl_and_bvh_hold_the_same_motion(run, lines):
    folder, _ = run
    human = build_humanoid(1.75)
    clip = read_bvh(folder / "out.bvh")
    assert clip.n_frames == 126 and clip.frame_time == pytest.approx(1 / RATE)
    dof, gm = clip_to_posture_frames(clip, human)
    np.testing.assert_allclose(dof, [f["dof"] for f in lines[1:]], atol=1e-9)
    np.testing.assert_allclose(gm, [f["gm"] for f in lines[1:]], atol=1e-9)
    elbow = human.dof_index("l_elbow_flexion")
    assert dof[-1, elbow] == pytest.approx(1.0 + 0.3 * np.sin(2 * np.pi * 2.0 * 1.5), abs=1e-6)


def test_bad_scenario_exits_2_with_a_located_message(tmp_path):
    bad = SCENARIO.replace("amplitude = 0.3", 'amplitude = "wide"').replace(
        'action = "elbow"', 'action = "elbo"')
    (tmp_path / "bad.toml").write_text(bad)
    done = _animate("bad.toml", "--bvh", "out.bvh", "--jsonl", "out.jsonl", cwd=tmp_path)
    assert done.returncode == 2
    amplitude = _line(bad, '"wide"')
    reference = _line(bad, '"elbo"')
    assert done.stderr.splitlines()[:2] == [
        f"bad.toml:{amplitude}: agents[0].actions[1].amplitude: parameter 'amplitude' must "
        "be a number, got 'wide'",
        f"bad.toml:{reference}: timeline[1].action: agent 'ann' has no action 'elbo' "
        "(actions: arm)"]
    assert not (tmp_path / "out.bvh").exists() and not (tmp_path / "out.jsonl").exists()
    refused = SCENARIO.replace("priority = 1", "priority = 0")
    (tmp_path / "refused.toml").write_text(refused)
    done = _animate("refused.toml", "--jsonl", "out.jsonl", cwd=tmp_path)
    assert done.returncode == 2
    where = f"refused.toml:{_line(refused, '[[timeline]]', 2)}: timeline[1]"
    assert f"{where}: at t = 1.0000 s (start 'elbow'): refused" in done.stderr
    assert "L_L_ARM" in done.stderr
    assert not (tmp_path / "out.jsonl").exists()
    done = _animate("refused.toml", "--agent", "bob", cwd=tmp_path)
    assert done.returncode == 2 and "no agent 'bob' (agents: ann)" in done.stderr
    done = _animate("refused.toml", "--bvh", "no/such/dir/out.bvh", cwd=tmp_path)
    assert done.returncode == 2 and done.stderr.strip() == (
        "mocapd animate: error: --bvh: no folder 'no/such/dir' to write out.bvh in "
        "(see mocapd animate --help)")
    done = _animate("missing.toml", cwd=tmp_path)
    assert done.returncode == 2 and "no such file or shipped scenario" in done.stderr


def test_demo_by_name_checks_and_long_renders_show_progress(tmp_path):
    done = _animate("demo", "--check", cwd=tmp_path)
    assert done.returncode == 0 and "demo.toml: ok (1 agent(s), 10 command(s), 10 s)" in \
        done.stderr
    (tmp_path / "scene.toml").write_text(SCENARIO)
    done = _animate("scene.toml", "--rate", "120", "--duration", "20", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    progress = [line for line in done.stderr.splitlines() if "frames (" in line]
    assert [p.split("(")[1] for p in progress] == ["25%)", "50%)", "75%)"]
    assert "2401 frames at 120 Hz" in done.stderr
