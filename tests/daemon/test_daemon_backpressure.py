"""Back-pressure: a subscriber that connects and never reads must not stop the daemon,
cost another subscriber a message or grow the daemon's memory without bound, and a
CONFLATE subscriber still gets the newest posture.

How fast the daemon publishes meanwhile and how old a conflated posture is are figures
of ``make bench`` (``benchmarks/bench_backpressure.py``), not tests.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import zmq
from support import free_port

from mocapd.protocol import Subscriber

RATE = 400.0


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bp")
    control, publish = free_port(), free_port()
    rig = tmp / "rig.toml"
    rig.write_text(textwrap.dedent(f"""
        [daemon]
        control = "tcp://127.0.0.1:{control}"
        publish = "tcp://127.0.0.1:{publish}"
        rate = {RATE}
        publish_joints = true
        send_hwm = 200

        """) + "".join(f"""
        [[agents]]
        name = "{name}"
        [[agents.actions]]
        kind = "nod"
        name = "nod"
        start = true
        [[agents.actions]]
        kind = "breathing"
        name = "breath"
        start = true
        """ for name in ("alice", "bob")), encoding="utf-8")
    proc = subprocess.Popen([sys.executable, "-m", "mocapd", "run", "--config", str(rig)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    endpoint = f"tcp://127.0.0.1:{publish}"
    with Subscriber(endpoint, agents=["alice"]) as probe:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and probe.recv(0.5) is None:
            assert proc.poll() is None, proc.stderr.read()
    yield proc, endpoint
    proc.terminate()
    assert proc.wait(10) == 0, proc.stderr.read()


def _postures(sub: Subscriber, count: int, timeout: float = 120.0) -> list:
    """The next ``count`` postures a subscriber receives (a loaded machine publishes
    slower; the deadline only catches a daemon that stopped)."""
    got: list = []
    deadline = time.monotonic() + timeout
    while len(got) < count:
        assert time.monotonic() < deadline, f"{len(got)} of {count} postures"
        msg = sub.recv(0.5)
        if msg is not None and msg.kind == "posture":
            got.append(msg)
    return got


def _stuck_subscribers(endpoint: str, count: int) -> list[zmq.Socket]:
    """Subscribers that connect, take everything, and never read."""
    ctx = zmq.Context.instance()
    stuck = []
    for _ in range(count):
        s = ctx.socket(zmq.SUB)
        s.linger = 0
        s.rcvhwm = 10
        s.setsockopt(zmq.RCVBUF, 4096)
        s.setsockopt(zmq.SUBSCRIBE, b"")
        s.connect(endpoint)
        stuck.append(s)
    return stuck


def test_a_stuck_subscriber_neither_stops_the_daemon_nor_grows_its_memory(daemon):
    proc, endpoint = daemon
    stuck = _stuck_subscribers(endpoint, 3)
    try:
        with Subscriber.recorder(endpoint, agents=["alice"], topics=("posture",)) as sub:
            # ~5 kB per posture for each stuck subscriber: the kernel's socket buffers
            # fill first, then the daemon's queue up to send_hwm messages, and nothing
            # more after that. Counted in postures, not seconds, so that a slow machine
            # fills them as far before measuring.
            _postures(sub, int(3 * RATE))
            rss_filled = _rss_kib(proc.pid)
            during = _postures(sub, int(3 * RATE))
            rss_later = _rss_kib(proc.pid)
            # the reading subscriber loses nothing and the daemon keeps publishing
            assert sum(sub.gaps.values()) == 0
            assert [m.seq for m in during] == list(range(during[0].seq,
                                                         during[0].seq + len(during)))
        # bounded: unbounded queues would grow by ~18 MB over these postures
        assert rss_later - rss_filled < 3000, (rss_filled, rss_later)
        assert proc.poll() is None
    finally:
        for s in stuck:
            s.close()


def test_a_conflate_subscriber_gets_the_newest_posture_while_another_is_stuck(daemon):
    _, endpoint = daemon
    [stuck] = _stuck_subscribers(endpoint, 1)
    try:
        with Subscriber(endpoint, agents=["alice"], conflate=True) as latest, \
                Subscriber.recorder(endpoint, agents=["alice"], topics=("posture",)) as rec:
            [first] = _postures(latest, 1)
            # A slow reader: while it does not read, a keep-all subscriber sees the daemon
            # publish 200 more postures.
            while (newest := _postures(rec, 1)[0]).seq < first.seq + 200:
                pass
            [taken] = _postures(latest, 1)
        # latest-only: the newest posture (give or take the ones in flight), never the
        # backlog a keep-all socket would hand out (first.seq + 1)
        assert taken.seq >= newest.seq - 50, (first.seq, newest.seq, taken.seq)
    finally:
        stuck.close()
