"""A simulator killed with -9 leaves its ``mocapd-sim-*`` directory; the next server that
starts removes it, and never a directory whose process still runs."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from mocapd.simulators.flock import FlockDevice
from mocapd.simulators.pty_server import (
    DIR_PREFIX,
    OWNER_FILE,
    PtySerialServer,
    remove_stale_dirs,
)

SERVE = """
import sys, time
from mocapd.simulators.flock import FlockDevice
from mocapd.simulators.pty_server import PtySerialServer
server = PtySerialServer(FlockDevice()).start()
print(server.path, flush=True)
time.sleep(600)
"""


@pytest.fixture
def tmp_root(tmp_path, monkeypatch):
    """Servers of this test (and its children) make their directories here."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    return tmp_path


def _serve(root: Path) -> tuple[subprocess.Popen, Path]:
    proc = subprocess.Popen([sys.executable, "-c", SERVE], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "TMPDIR": str(root)})
    assert proc.stdout is not None
    link = Path(proc.stdout.readline().strip())
    assert link.parent.name.startswith(DIR_PREFIX), link
    return proc, link.parent


def _ours(root: Path) -> set[Path]:
    return {p for p in root.iterdir() if p.name.startswith(DIR_PREFIX)}


def test_a_killed_servers_directory_goes_at_the_next_start_a_live_ones_stays(tmp_root):
    killed, killed_dir = _serve(tmp_root)
    live, live_dir = _serve(tmp_root)
    try:
        assert (killed_dir / OWNER_FILE).read_text().split()[0] == str(killed.pid)
        killed.send_signal(signal.SIGKILL)
        killed.wait(30)
        assert killed_dir.is_dir()  # what kill -9 leaves
        server = PtySerialServer(FlockDevice()).start()
        try:
            mine = Path(server.path).parent
            assert not killed_dir.exists()
            assert live_dir.is_dir() and (live_dir / OWNER_FILE).exists()
            assert _ours(tmp_root) == {live_dir, mine}
        finally:
            server.stop()
        assert not mine.exists()
    finally:
        live.kill()
        live.wait(30)
    assert live_dir.is_dir()
    assert remove_stale_dirs(str(tmp_root)) == [str(live_dir)]


def test_a_reused_pid_does_not_keep_a_stale_directory(tmp_root):
    """The owner file holds the process's start time too: a live process that got the
    dead owner's pid is not the owner."""
    stale = tmp_root / f"{DIR_PREFIX}reused"
    stale.mkdir()
    (stale / OWNER_FILE).write_text(f"{os.getpid()} 1\n")  # our pid, another start time
    if not Path(f"/proc/{os.getpid()}/stat").exists():
        pytest.skip("no /proc: the start time cannot be checked")
    assert remove_stale_dirs(str(tmp_root)) == [str(stale)]


def test_directories_it_cannot_vouch_for_are_left_alone(tmp_root):
    unowned = tmp_root / f"{DIR_PREFIX}new"  # no owner file, made just now
    unowned.mkdir()
    os.symlink("/dev/pts/999", unowned / "flock")
    old = tmp_root / f"{DIR_PREFIX}old"  # no owner file, an hour old, only a symlink
    old.mkdir()
    os.symlink("/dev/pts/998", old / "flock")
    hour_ago = time.time() - 7200
    os.utime(old, (hour_ago, hour_ago))
    other = tmp_root / "mocapd-demo-x"  # not a simulator's
    other.mkdir()
    assert remove_stale_dirs(str(tmp_root)) == [str(old)]
    assert unowned.is_dir() and other.is_dir()
    assert not old.exists()
