"""``mocapd record-bvh --overwrite``: the old BVH stays until a recording with frames in it
ends; until then the recording goes live to a partial BVH beside it (valid after every
flush), which a crash or kill leaves with what was recorded. A recording that gets
nothing (no daemon, no such agent, no posture) removes its partial file and keeps the old
one."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import zmq
from support import signal_when, wait_until, waving_alice_config

from mocapd.cli.main import main
from mocapd.io.bvh import BvhError, read_bvh
from mocapd.models.humanoid import build_humanoid
from mocapd.protocol import SkeletonMessage, encode, topics

MINE = "what the user recorded before\n"


@pytest.fixture(scope="module")
def daemon():
    """A running daemon (the service in this process) publishing agent alice at 50 Hz:
    its data endpoint."""
    from mocapd.daemon.service import Service

    with Service(waving_alice_config()) as service:
        yield service.endpoints["publish"]


def _frames(path: Path) -> int:
    """Frames in the BVH at ``path`` so far (0 while it is not there or not written yet)."""
    try:
        return read_bvh(path).n_frames if path.exists() else 0
    except BvhError:
        return 0


def _record(endpoint: str, out: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "mocapd", "record-bvh", str(out), "--agent", "alice",
         "--endpoint", endpoint, "--overwrite"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})


def _signal_when_recorded(proc: subprocess.Popen, partial: Path, old: Path,
                          signum: int, frames: int = 60, timeout: float = 60.0) -> str:
    """Once ``partial`` holds ``frames`` frames (the old file checked untouched meanwhile),
    send ``signum`` to ``proc`` and return its stderr when it has ended."""
    def check() -> None:
        assert old.read_text() == MINE, "the old BVH was replaced while recording"
        assert proc.poll() is not None or _frames(partial) >= frames

    return signal_when(proc, lambda: old.read_text() != MINE or _frames(partial) >= frames,
                       signum, timeout, check)


def test_overwrite_keeps_the_old_bvh_until_the_recording_ends(daemon, tmp_path):
    take = tmp_path / "take.bvh"
    take.write_text(MINE)
    partial = tmp_path / "take.partial.bvh"

    # Killed while it records: the old file stays, the partial one is a valid BVH.
    err = _signal_when_recorded(_record(daemon, take), partial, take, signal.SIGKILL)
    assert f"recording to {partial}; it replaces {take}" in err
    assert take.read_text() == MINE
    assert read_bvh(partial).n_frames >= 60

    # One that ends (Ctrl-C) replaces the old file; the killed run's partial file is kept
    # (this one records beside it under another name).
    killed = partial.read_bytes()
    partial_2 = tmp_path / "take.partial-2.bvh"
    proc = _record(daemon, take)
    err = _signal_when_recorded(proc, partial_2, take, signal.SIGINT)
    assert proc.returncode == 0, err
    assert f"recording to {partial_2}" in err and f"frames of alice to {take}" in err
    assert read_bvh(take).n_frames >= 60
    assert partial.read_bytes() == killed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["take.bvh", "take.partial.bvh"]


def _kept_after(capsys, take: Path, *argv: str) -> str:
    """Run record-bvh --overwrite over ``take`` (which holds MINE), expect exit 1 with the
    old file kept and no partial file left; its stderr."""
    rc = main(["record-bvh", str(take), "--overwrite", *argv])
    err = capsys.readouterr().err
    assert rc == 1, err
    assert take.read_text() == MINE
    assert sorted(p.name for p in take.parent.iterdir()) == [take.name]
    assert f"recording to {take.parent / 'take.partial.bvh'}" in err
    assert err.rstrip().endswith(f"({take} kept as it was)"), err
    return err


def test_no_daemon_keeps_the_old_bvh(tmp_path, capsys):
    take = tmp_path / "take.bvh"
    take.write_text(MINE)
    with zmq.Context() as context, context.socket(zmq.PUB) as silent:
        port = silent.bind_to_random_port("tcp://127.0.0.1")
        err = _kept_after(capsys, take, "--agent", "alice", "--endpoint",
                          f"tcp://127.0.0.1:{port}", "--wait", "0.5")
    assert "no skeleton of alice" in err


def test_an_absent_agent_keeps_the_old_bvh(daemon, tmp_path, capsys):
    take = tmp_path / "take.bvh"
    take.write_text(MINE)
    err = _kept_after(capsys, take, "--agent", "bob", "--endpoint", daemon, "--wait", "1")
    assert "no skeleton of bob" in err


def test_a_skeleton_without_postures_keeps_the_old_bvh(tmp_path):
    """The skeleton arrives (its hierarchy is written to the partial file) and no posture
    before SIGTERM: the partial file is removed, the old one kept."""
    take = tmp_path / "take.bvh"
    take.write_text(MINE)
    partial = tmp_path / "take.partial.bvh"
    context = zmq.Context()
    xpub = context.socket(zmq.XPUB)
    xpub.setsockopt(zmq.XPUB_VERBOSE, 1)
    xpub.linger = 0
    port = xpub.bind_to_random_port("tcp://127.0.0.1")
    stop = threading.Event()
    skeleton = SkeletonMessage.from_skeleton(build_humanoid(), "alice")

    def serve() -> None:  # the skeleton to every subscription, never a posture
        while not stop.is_set():
            if xpub.poll(5):
                event = topics.parse_subscription(xpub.recv())
                if event and event[0] and topics.matching_names(event[1], "skeleton",
                                                                ["alice"]):
                    xpub.send(encode(skeleton))

    thread = threading.Thread(target=serve)
    thread.start()
    proc = _record(f"tcp://127.0.0.1:{port}", take)
    try:
        wait_until(lambda: proc.poll() is not None or take.read_text() != MINE
                   or (partial.exists() and read_bvh_or_none(partial) is not None), 60.0)
        assert take.read_text() == MINE and proc.poll() is None
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        stop.set()
        thread.join()
        xpub.close()
        context.term()
    assert proc.returncode == 1, err
    assert take.read_text() == MINE
    assert sorted(p.name for p in tmp_path.iterdir()) == ["take.bvh"]
    assert "no posture of alice was recorded" in err and "interrupted" in err
    assert err.rstrip().endswith(f"({take} kept as it was)"), err


def read_bvh_or_none(path: Path):
    """The BVH at ``path``, or None while it is not written yet."""
    try:
        return read_bvh(path)
    except (BvhError, OSError):
        return None
