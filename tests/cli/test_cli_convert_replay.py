"""Posture recordings of the daemon are not a dead end: ``mocapd convert REC --bvh`` writes
the BVH record-bvh would have written, ``mocapd replay REC`` publishes them again as a
daemon does (a real XPUB on loopback, read by the protocol's Subscriber and by watch)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest
from support import REPO, free_port, wait_until

from mocapd.cli.main import main

RATE = 50.0
FRAMES = 40
#: the DOF that moves in the recording, and by how much per frame (radians)
MOVING, STEP = 10, 0.01


@pytest.fixture(scope="module")
def skeleton():
    from mocapd.models.humanoid import build_humanoid

    return build_humanoid()


def write_recording(path, skeleton, frames=FRAMES, agent="alice", lose=(), tail=b""):
    """A posture recording written by the daemon's own writer: one DOF ramps, the GM
    walks along x; the postures ``lose`` are left out (lost on the way)."""
    from mocapd.daemon.publisher import PostureRecording
    from mocapd.protocol.schema import PostureMessage, Stamps
    from mocapd.protocol.skeleton_message import SkeletonMessage

    rec = PostureRecording(path, agent, SkeletonMessage.from_skeleton(skeleton, agent)
                           .to_payload())
    t0 = 1_000_000_000_000
    period = int(1e9 / RATE)
    for i in range(frames):
        if i in lose:
            continue
        dof = np.array(skeleton.rest_dof, dtype=np.float32)
        dof[MOVING] = STEP * i
        stamps = Stamps(receive_ns=t0 + i * period - 2_000_000,
                        blend_ns=t0 + i * period - 500_000, publish_ns=t0 + i * period)
        rec.write(PostureMessage(agent, i, skeleton.version, dof,
                                 np.array([0.01 * i, 0.9, 0.0]),
                                 np.array([1.0, 0.0, 0.0, 0.0]), stamps=stamps).to_payload())
    rec.close()
    if tail:
        with open(path, "ab") as f:
            f.write(tail)
    return path


def test_convert_writes_the_bvh_with_the_recorded_motion_and_rate(tmp_path, skeleton,
                                                                  capsys):
    from mocapd.io.bvh import clip_to_posture_frames, read_bvh

    rec = write_recording(tmp_path / "take.mcp", skeleton, lose=(20,))
    out = tmp_path / "take.bvh"
    summary = tmp_path / "s.json"
    assert main(["convert", str(rec), "--bvh", str(out), "--summary-json", str(summary)]) == 0
    err = capsys.readouterr().err
    assert f"{FRAMES} frames of alice to {out}" in err and "1 lost (1 filled)" in err
    clip = read_bvh(out)
    assert clip.frame_time == pytest.approx(1.0 / RATE, rel=1e-6)
    dof, gm = clip_to_posture_frames(clip, skeleton)
    assert len(dof) == FRAMES
    ramp = dof[:, MOVING]
    assert ramp[5] == pytest.approx(5 * STEP, abs=1e-4)
    assert ramp[20] == pytest.approx(ramp[19], abs=1e-6)  # the lost one repeats the last
    assert gm[-1][0, 3] == pytest.approx(0.01 * (FRAMES - 1), abs=1e-4)
    facts = json.loads(summary.read_text())
    assert facts["frames"] == FRAMES and facts["gaps"] == 1


def test_convert_refuses_an_existing_output_without_overwrite(tmp_path, skeleton, capsys):
    rec = write_recording(tmp_path / "take.mcp", skeleton)
    out = tmp_path / "take.bvh"
    out.write_text("mine")
    assert main(["convert", str(rec), "--bvh", str(out)]) == 2
    assert "exists (use --overwrite)" in capsys.readouterr().err
    assert out.read_text() == "mine"
    assert main(["convert", str(rec), "--bvh", str(out), "--overwrite"]) == 0
    assert out.read_text().startswith("HIERARCHY")


def test_convert_of_a_cut_recording_keeps_its_whole_postures(tmp_path, skeleton, capsys):
    rec = write_recording(tmp_path / "cut.mcp", skeleton, tail=b"\x8f\xa5agent")
    assert main(["convert", str(rec), "--bvh", str(tmp_path / "cut.bvh")]) == 0
    err = capsys.readouterr().err
    assert f"{FRAMES} frames" in err and "cut short" in err


def test_a_recording_is_found_by_its_ctl_name_in_the_recordings_directory(
        tmp_path, skeleton, capsys, monkeypatch):
    """The README's `mocapd convert take1` / `mocapd replay take1`: NAME of ctl record
    start is looked up in the daemon's default recordings directory when no such file
    is here; a name found nowhere says where it was looked for."""
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
    stored = tmp_path / "data" / "mocapd" / "recordings"
    stored.mkdir(parents=True)
    write_recording(stored / "take1", skeleton)
    monkeypatch.chdir(tmp_path)
    assert main(["convert", "take1", "--bvh", str(tmp_path / "take1.bvh")]) == 0
    assert "40 frames of alice" in capsys.readouterr().err
    assert (tmp_path / "take1.bvh").read_text().startswith("HIERARCHY")
    assert main(["convert", "take2", "--bvh", str(tmp_path / "take2.bvh")]) == 2
    err = capsys.readouterr().err
    assert f"take2: no such file here nor in the daemon's default recordings directory " \
           f"{stored}" in err
    port = free_port()
    assert main(["replay", "take1", "--publish", f"tcp://127.0.0.1:{port}", "--speed", "inf",
                 "--seconds", "30"]) == 0
    assert f"alice from {stored / 'take1'}" in capsys.readouterr().err


def test_convert_refuses_what_is_not_a_posture_recording(tmp_path, capsys):
    other = tmp_path / "x.mcp"
    other.write_bytes(b"\x93\x01\x02\x03")
    assert main(["convert", str(other), "--bvh", str(tmp_path / "x.bvh")]) == 2
    assert "not a mocapd posture recording" in capsys.readouterr().err
    assert main(["convert", str(tmp_path / "none.mcp"), "--bvh", str(tmp_path / "y.bvh")]) == 2
    assert not (tmp_path / "x.bvh").exists() and not (tmp_path / "y.bvh").exists()


def test_replay_publishes_like_a_daemon(tmp_path, skeleton):
    from mocapd.apps.replay import PostureRecordingFile, RecordingReplay
    from mocapd.protocol import Subscriber

    rec = write_recording(tmp_path / "take.mcp", skeleton)
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    replay = RecordingReplay(PostureRecordingFile.open(rec), endpoint, loop=True,
                             agent="bob").start()
    stop = threading.Event()
    got: list = []
    with Subscriber(endpoint, topics=("posture", "skeleton", "status")) as sub:
        thread = threading.Thread(target=replay.run, args=(stop,))
        thread.start()
        try:
            def enough() -> bool:
                message = sub.recv(timeout=0.2)
                if message is not None and message.kind == "posture":
                    got.append(message)
                return len(got) >= FRAMES + 10  # into the second lap
            assert wait_until(enough, 60.0), len(got)
        finally:
            stop.set()
            thread.join(30)
            replay.close()
    assert not thread.is_alive()
    assert {m.name for m in got} == {"bob"}
    seqs = [m.seq for m in got]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # no gap, no restart at a lap
    # The skeleton is sent to each new skeleton subscriber, as from a daemon; the posture
    # and skeleton sockets subscribe separately, so a busy machine may deliver a posture
    # or two first. From the skeleton on, every posture carries it.
    with_skeleton = [m.skeleton is not None for m in got]
    assert any(with_skeleton)
    assert all(with_skeleton[with_skeleton.index(True):])
    ramp = [float(m.body.dof[MOVING]) for m in got]
    first = round(ramp[0] / STEP)
    expected = [STEP * ((first + k) % FRAMES) for k in range(len(ramp))]
    assert ramp == pytest.approx(expected, abs=1e-6)
    age = [m.age_ns for m in got]
    assert all(a is not None and 0 <= a < 5e9 for a in age)  # stamps on this host's clock
    stamps = got[-1].body.stamps
    assert stamps.publish_ns - stamps.receive_ns == 2_000_000  # stage durations kept
    assert replay.summary.laps >= 1


def test_replay_cli_is_seen_by_watch_and_stops_on_sigterm(tmp_path, skeleton):
    rec = write_recording(tmp_path / "take.mcp", skeleton)
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "mocapd", "replay", str(rec), "--loop",
                             "--publish", endpoint], stderr=subprocess.PIPE, text=True,
                            cwd=REPO)
    try:
        assert "mocapd replay: alice" in proc.stderr.readline()
        watch = subprocess.run([sys.executable, "-m", "mocapd", "watch", "--endpoint",
                                endpoint, "--json", "--seconds", "2.5", "--interval", "1"],
                               capture_output=True, text=True, timeout=120, cwd=REPO)
        assert watch.returncode == 0, watch.stderr
        reports = [json.loads(line) for line in watch.stdout.splitlines()]
        assert any(r["agents"].get("alice", {}).get("postures", 0) > 0 for r in reports)
        assert all(r["agents"].get("alice", {}).get("gaps", 0) == 0 for r in reports)
        proc.send_signal(signal.SIGTERM)
        rest = proc.communicate(timeout=60)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, rest
    assert "postures of alice" in rest and "interrupted" in rest


def test_replay_usage_errors(tmp_path, skeleton, capsys):
    rec = write_recording(tmp_path / "take.mcp", skeleton)
    assert main(["replay", str(rec), "--publish", "tcp://10.1.2.3:7701"]) == 2
    assert "CURVE" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "none.mcp")]) == 2
    with pytest.raises(SystemExit) as exit_:
        main(["replay", str(rec), "--speed", "0"])
    assert exit_.value.code == 2
    port = free_port()
    import zmq

    with zmq.Context() as context, context.socket(zmq.PUB) as taken:
        taken.bind(f"tcp://127.0.0.1:{port}")
        assert main(["replay", str(rec), "--publish", f"tcp://127.0.0.1:{port}"]) == 1
    assert "a daemon already there?" in capsys.readouterr().err


def test_convert_writes_another_rig_with_target(tmp_path, skeleton, capsys):
    from mocapd.io.bvh import read_bvh

    rec = write_recording(tmp_path / "take.mcp", skeleton)
    out = tmp_path / "mixamo.bvh"
    assert main(["convert", str(rec), "--bvh", str(out), "--target", "mixamo"]) == 0
    clip = read_bvh(out)
    assert any(name.startswith("mixamorig") for name in clip.joint_names)
    assert main(["convert", str(rec), "--bvh", str(tmp_path / "x.bvh"), "--target",
                 "no-such-rig"]) == 2
    assert "--target" in capsys.readouterr().err and not (tmp_path / "x.bvh").exists()
