"""``mocapd record-bvh`` and ``mocapd.io.posture_recording``: published postures to a BVH file
that ``mocapd.io.bvh.read_bvh`` loads with the published DOF, gaps counted and filled, the
file valid after each flush and after Ctrl-C."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zmq
from support import wait_until, waving_alice_config

from mocapd.cli.main import main
from mocapd.io.bvh import BvhError, clip_to_posture_frames, read_bvh
from mocapd.io.posture_recording import BvhStreamWriter, PostureRecorder, skeleton_from_message
from mocapd.models.humanoid import build_humanoid
from mocapd.protocol import SkeletonMessage, decode, encode, topics
from mocapd.protocol.schema import PostureMessage, Stamps

SKELETON = build_humanoid()
PERIOD_NS = 10_000_000  # 100 Hz in the stamps, whatever the real pace


def _dof(seq: int) -> np.ndarray:
    """A posture that differs per sequence number, inside the joint limits."""
    lo, hi = SKELETON.dof_limits[:, 0], SKELETON.dof_limits[:, 1]
    phase = np.linspace(0.0, 2 * np.pi, SKELETON.n_dof, endpoint=False)
    s = 0.5 + 0.4 * np.sin(phase + 0.05 * seq)
    return (lo + s * (hi - lo)).astype(np.float32)


def _posture(seq: int, agent: str = "alice", version: int | None = None) -> PostureMessage:
    return PostureMessage(
        agent=agent, seq=seq,
        skeleton_version=SKELETON.version if version is None else version, dof=_dof(seq),
        gm_position=np.array([0.01 * seq, 0.95, -0.02 * seq], np.float32),
        gm_quaternion=np.array([np.cos(0.01 * seq), 0, np.sin(0.01 * seq), 0], np.float32),
        stamps=Stamps(sample_ns=10**12 + seq * PERIOD_NS, publish_ns=time.monotonic_ns()))


def _wire(message):
    return decode(encode(message)).message


def _skeleton_message(agent: str = "alice") -> SkeletonMessage:
    return _wire(SkeletonMessage.from_skeleton(SKELETON, agent))


class DaemonLikePublisher:
    """An XPUB that, like the daemon, republishes the skeleton to every new subscription
    that matches it, and publishes postures (every 37th sequence number lost)."""

    def __init__(self) -> None:
        self.context = zmq.Context()
        self.socket = self.context.socket(zmq.XPUB)
        self.socket.setsockopt(zmq.XPUB_VERBOSE, 1)
        self.socket.linger = 0
        self.socket.bind("tcp://127.0.0.1:0")
        self.endpoint = self.socket.getsockopt_string(zmq.LAST_ENDPOINT)
        self.sent: dict[int, PostureMessage] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        seq = 0
        skeleton_seq = 0
        frame = SkeletonMessage.from_skeleton(SKELETON, "alice")
        while not self._stop.is_set():
            if self.socket.poll(5):
                event = topics.parse_subscription(self.socket.recv())
                if event and event[0] and topics.matching_names(event[1], "skeleton",
                                                                ["alice"]):
                    frame.seq = skeleton_seq
                    skeleton_seq += 1
                    self.socket.send(encode(frame))
            seq += 1
            posture = _posture(seq)
            if seq % 37 == 0:
                continue
            self.sent[seq] = _wire(posture)
            self.socket.send(encode(posture))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.socket.close(linger=0)
        self.context.term()


@pytest.fixture
def publisher():
    p = DaemonLikePublisher()
    yield p
    p.close()


def test_record_bvh_loads_with_the_published_dof(publisher, tmp_path, capsys):
    out = tmp_path / "take.bvh"
    summary_path = tmp_path / "summary.json"
    rc = main(["record-bvh", str(out), "--agent", "alice", "--endpoint", publisher.endpoint,
               "--seconds", "1.2", "--summary-json", str(summary_path)])
    assert rc == 0
    summary = json.loads(summary_path.read_text())
    first, last = summary["first_seq"], summary["last_seq"]
    clip = read_bvh(out)
    assert clip.n_frames == summary["frames"] == last - first + 1
    assert clip.frame_time == pytest.approx(PERIOD_NS / 1e9, rel=1e-9)
    assert summary["rate_source"] == "sample_ns"
    lost = [s for s in range(first, last + 1) if s not in publisher.sent]
    assert lost and summary["gaps"] == summary["filled"] == len(lost)
    dof, gm = clip_to_posture_frames(clip, skeleton_from_message(_skeleton_message()))
    expected = np.stack([publisher.sent[s if s in publisher.sent else s - 1].dof
                         for s in range(first, last + 1)])  # a lost one holds the last
    np.testing.assert_allclose(dof, expected, atol=2e-6)
    gm_expected = np.stack([publisher.sent[s if s in publisher.sent else s - 1].gm
                            for s in range(first, last + 1)])
    np.testing.assert_allclose(gm[:, :3, 3], gm_expected[:, :3, 3], atol=1e-6)
    np.testing.assert_allclose(gm[:, :3, :3], gm_expected[:, :3, :3], atol=1e-5)
    assert f"{summary['frames']} frames of alice" in capsys.readouterr().err


def test_usage_and_no_skeleton(tmp_path, capsys):
    existing = tmp_path / "x.bvh"
    existing.write_text("keep me")
    assert main(["record-bvh", str(existing), "--agent", "alice"]) == 2
    assert existing.read_text() == "keep me"
    assert main(["record-bvh", str(tmp_path / "y.bvh"), "--agent", "a.b"]) == 2
    assert main(["record-bvh", str(tmp_path / "no" / "y.bvh"), "--agent", "alice"]) == 2
    with zmq.Context() as context, context.socket(zmq.PUB) as silent:
        port = silent.bind_to_random_port("tcp://127.0.0.1")
        rc = main(["record-bvh", str(tmp_path / "z.bvh"), "--agent", "alice", "--endpoint",
                   f"tcp://127.0.0.1:{port}", "--wait", "0.5"])
    assert rc == 1
    assert "no skeleton of alice" in capsys.readouterr().err
    assert not (tmp_path / "z.bvh").exists()


def test_recorder_counts_gaps_restarts_versions_and_early_postures(tmp_path):
    recorder = PostureRecorder(tmp_path / "r.bvh", "alice", rate=50.0, max_fill=3)
    recorder.feed_posture(_wire(_posture(1)))               # before the skeleton
    recorder.feed_skeleton(_skeleton_message())
    recorder.feed_skeleton(_skeleton_message("bob"))        # another agent: ignored
    for seq in (2, 3, 5, 10, 11):                           # 1 lost (filled), 4 lost (not)
        recorder.feed_posture(_wire(_posture(seq)))
    recorder.feed_posture(_wire(_posture(12, version=SKELETON.version + 1)))
    recorder.feed_posture(_wire(_posture(1)))               # the publisher restarted
    recorder.feed_posture(_wire(_posture(5, agent="bob")))  # not ours
    summary = recorder.close()
    assert (summary.received, summary.skipped_before_skeleton,
            summary.skipped_other_skeleton) == (8, 1, 1)
    assert (summary.gaps, summary.filled, summary.restarts) == (5, 1, 1)
    assert summary.frames == 7  # 2, 3, (3), 5, 10, 11, 1
    assert summary.frame_time == pytest.approx(0.02) and summary.rate_source == "option"
    clip = read_bvh(tmp_path / "r.bvh")
    dof, _ = clip_to_posture_frames(clip, SKELETON)
    order = [2, 3, 3, 5, 10, 11, 1]
    np.testing.assert_allclose(dof, np.stack([_dof(s) for s in order]), atol=2e-6)


def test_stream_writer_file_is_valid_after_every_flush(tmp_path):
    path = tmp_path / "w.bvh"
    writer = BvhStreamWriter(path, SKELETON, 1 / 120)
    writer.flush()
    assert read_bvh(path).n_frames == 0
    for chunk in range(3):
        for k in range(5):
            writer.add(_dof(10 * chunk + k), np.eye(4))
        writer.frame_time = 1 / (100 + chunk)
        writer.flush()
        clip = read_bvh(path)
        assert clip.n_frames == 5 * (chunk + 1)
        assert clip.frame_time == pytest.approx(1 / (100 + chunk))
    writer.close()
    dof, _ = clip_to_posture_frames(read_bvh(path), SKELETON)
    np.testing.assert_allclose(dof[-1], _dof(24), atol=2e-6)


def test_object_skeleton_round_trip():
    from mocapd.models.objects import load_object

    box = load_object("box")
    message = _wire(SkeletonMessage.from_skeleton(box, "box1"))
    rebuilt = skeleton_from_message(message)
    assert rebuilt.node_names == box.node_names and rebuilt.n_dof == box.n_dof
    np.testing.assert_allclose(rebuilt.local_offsets, box.local_offsets, atol=1e-6)


def _frames_written(path) -> int:
    """Frames in the BVH the recorder is writing so far; 0 while it is still being
    created (a file whose header is not written yet reads as empty)."""
    try:
        return read_bvh(path).n_frames if path.exists() else 0
    except BvhError:
        return 0


@pytest.mark.parametrize("stop_signal", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_or_sigterm_finishes_the_file(publisher, tmp_path, stop_signal):
    out = tmp_path / "stopped.bvh"
    proc = subprocess.Popen(
        [sys.executable, "-m", "mocapd", "record-bvh", str(out), "--agent", "alice",
         "--endpoint", publisher.endpoint],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        assert wait_until(lambda: _frames_written(out) >= 50, 60.0)
        proc.send_signal(stop_signal)
        _, err = proc.communicate(timeout=60.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "interrupted" in err
    clip = read_bvh(out)
    assert clip.n_frames >= 50
    assert clip.frame_time == pytest.approx(0.01)


def test_against_the_real_daemon_service(tmp_path):
    from mocapd.daemon.service import Service
    from mocapd.protocol import Subscriber

    config = waving_alice_config()
    out = tmp_path / "service.bvh"
    summary_path = tmp_path / "s.json"
    with Service(config) as service, \
            Subscriber.recorder(service.endpoints["publish"], agents=["alice"]) as sub:
        seen: dict[int, np.ndarray] = {}
        stop = threading.Event()

        def collect() -> None:
            while not stop.is_set():
                message = sub.recv(timeout=0.1)
                if message is not None and message.kind == "posture":
                    seen[message.seq] = message.dof

        thread = threading.Thread(target=collect)
        thread.start()
        try:
            rc = main(["record-bvh", str(out), "--agent", "alice", "--endpoint",
                       service.endpoints["publish"], "--seconds", "1.0",
                       "--summary-json", str(summary_path)])
        finally:
            if summary_path.exists():  # the collector has seen what record-bvh saw
                last = json.loads(summary_path.read_text())["last_seq"]
                wait_until(lambda: last in seen, 30.0)
            stop.set()
            thread.join()
    assert rc == 0
    summary = json.loads(summary_path.read_text())
    assert summary["gaps"] == 0 and summary["rate_source"] == "publish_ns"
    assert summary["frame_time"] == pytest.approx(1 / 50, rel=0.3)
    clip = read_bvh(out)
    dof, _ = clip_to_posture_frames(clip, SKELETON)
    expected = np.stack([seen[s] for s in range(summary["first_seq"], summary["last_seq"] + 1)])
    np.testing.assert_allclose(dof, expected, atol=2e-6)
    moving = SKELETON.dof_index("l_shoulder_flexion")
    assert np.ptp(dof[:, moving]) > 0.1  # the oscillation is in the file


def test_control_endpoint_supplies_the_skeleton_when_none_is_published(tmp_path):
    from mocapd.protocol.control import handle_request

    context = zmq.Context()
    pub = context.socket(zmq.PUB)  # a plain PUB: never republishes the skeleton
    router = context.socket(zmq.ROUTER)
    for sock in (pub, router):
        sock.linger = 0
        sock.bind("tcp://127.0.0.1:0")
    asked: list[str] = []
    stop = threading.Event()

    def serve() -> None:
        seq = 0
        payload = SkeletonMessage.from_skeleton(SKELETON, "alice").to_payload()
        while not stop.is_set():
            if router.poll(5):
                identity, empty, raw = router.recv_multipart()

                def handler(request):
                    asked.append(request.op)
                    return payload

                router.send_multipart([identity, empty, handle_request(raw, handler)])
            seq += 1
            pub.send(encode(_posture(seq)))

    thread = threading.Thread(target=serve)
    thread.start()
    out = tmp_path / "ctl.bvh"
    try:
        rc = main(["record-bvh", str(out), "--agent", "alice", "--endpoint",
                   pub.getsockopt_string(zmq.LAST_ENDPOINT), "--control",
                   router.getsockopt_string(zmq.LAST_ENDPOINT), "--seconds", "0.5",
                   "--wait", "5"])
    finally:
        stop.set()
        thread.join()
        pub.close()
        router.close()
        context.term()
    assert rc == 0
    assert asked and set(asked) == {"get_skeleton"}
    assert read_bvh(out).n_frames > 10


# -- ``mocapd record --bvh``: the same recording through the record command -----------

def test_record_bvh_mode_writes_the_published_postures(tmp_path, capsys):
    publisher = DaemonLikePublisher()
    try:
        out = tmp_path / "take.bvh"
        rc = main(["record", "--bvh", str(out), "--agent", "alice", "--endpoint",
                   publisher.endpoint, "--seconds", "0.8"])
    finally:
        publisher.close()
    assert rc == 0
    clip = read_bvh(out)
    assert clip.n_frames > 10
    assert "frames of alice" in capsys.readouterr().err


def test_record_modes_are_not_mixed(tmp_path, capsys):
    assert main(["record", "--bvh", str(tmp_path / "x.bvh")]) == 2
    assert "--agent" in capsys.readouterr().err
    assert main(["record", "--bvh", str(tmp_path / "x.bvh"), "--agent", "a",
                 "--device", "flock"]) == 2
    assert "does not take --device" in capsys.readouterr().err
    assert main(["record", "--device", "flock"]) == 2
    assert "--out" in capsys.readouterr().err
