"""Back-pressure: a subscriber that connects and never reads must not slow the daemon or
grow its memory without bound, and a CONFLATE subscriber still gets fresh postures."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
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
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and probe.recv(0.5) is None:
            assert proc.poll() is None, proc.stderr.read()
    yield proc, endpoint
    proc.terminate()
    assert proc.wait(10) == 0, proc.stderr.read()


def _rate(endpoint: str, seconds: float) -> tuple[float, int]:
    """Postures per second seen by a keep-all subscriber, and its sequence gaps."""
    with Subscriber.recorder(endpoint, agents=["alice"], topics=("posture",)) as sub:
        first = sub.recv(2.0)
        assert first is not None
        count, t0 = 0, time.monotonic()
        last = first
        while time.monotonic() - t0 < seconds:
            msg = sub.recv(0.5)
            if msg is not None:
                count += 1
                last = msg
        span = (last.stamps.publish_ns - first.stamps.publish_ns) / 1e9
        return count / span, sum(sub.gaps.values())


def test_a_stuck_subscriber_neither_slows_the_daemon_nor_grows_its_memory(daemon):
    proc, endpoint = daemon
    baseline, gaps = _rate(endpoint, 1.0)
    assert baseline == pytest.approx(RATE, rel=0.2) and gaps == 0
    ctx = zmq.Context.instance()
    stuck = []
    for _ in range(3):
        s = ctx.socket(zmq.SUB)
        s.linger = 0
        s.rcvhwm = 10
        s.setsockopt(zmq.RCVBUF, 4096)
        s.setsockopt(zmq.SUBSCRIBE, b"")
        s.connect(endpoint)
        stuck.append(s)  # connected, never read
    try:
        # ~2 MB/s for each stuck subscriber: the kernel's socket buffers fill first, then
        # the daemon's queue up to send_hwm messages, and nothing more after that
        time.sleep(3.0)
        rss_filled = _rss_kib(proc.pid)
        during, gaps = _rate(endpoint, 3.0)
        rss_later = _rss_kib(proc.pid)
        assert during == pytest.approx(baseline, rel=0.15), (baseline, during)
        assert gaps == 0  # the reading subscriber loses nothing
        # bounded: unbounded queues would grow by ~6 MB/s here
        assert rss_later - rss_filled < 3000, (rss_filled, rss_later)
    finally:
        for s in stuck:
            s.close()


def test_a_conflate_subscriber_gets_fresh_postures_while_another_is_stuck(daemon):
    _, endpoint = daemon
    ctx = zmq.Context.instance()
    stuck = ctx.socket(zmq.SUB)
    stuck.linger = 0
    stuck.setsockopt(zmq.SUBSCRIBE, b"")
    stuck.connect(endpoint)
    try:
        time.sleep(1.0)
        with Subscriber(endpoint, agents=["alice"], conflate=True) as sub:
            ages = []
            t0 = time.monotonic()
            while time.monotonic() - t0 < 1.5:
                time.sleep(0.03)  # a slow reader: 30 ms per frame, postures every 4 ms
                msg = sub.recv(0.5)
                if msg is not None and msg.kind == "posture":
                    ages.append(msg.age_ns / 1e6)
        assert len(ages) > 20
        # newest posture: at most one publish period plus transport, never a backlog
        assert np.median(ages) < 4.0 and np.percentile(ages, 90) < 8.0, ages
    finally:
        stuck.close()
