"""Benchmark of back-pressure: the daemon's publish rate and memory with subscribers that
never read, and how old the newest posture is for a CONFLATE subscriber meanwhile.

The tests (``tests/daemon/test_daemon_backpressure.py``) check what holds on any machine:
nothing lost for a reading subscriber, bounded memory, a conflated posture that is the
newest. The wall-clock figures are measured here.

Run: ``.venv/bin/python benchmarks/bench_backpressure.py [--out FILE] [--seconds S]``.
Prints a JSON object; with ``--out`` (default ``benchmarks/results/latest/backpressure.json``)
also writes it there.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np
import zmq
from _daemon import free_tcp_endpoint, nodding_agent, run_daemon, stop, wait_for_posture
from _results import result_path

from mocapd.protocol import Subscriber

RATE = 400.0
HERE = Path(__file__).resolve().parent


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError("no VmRSS")


def _start_daemon(tmp: Path) -> tuple[subprocess.Popen, str]:
    endpoint = free_tcp_endpoint()
    rig = tmp / "rig.toml"
    rig.write_text(textwrap.dedent(f"""
        [daemon]
        control = "{free_tcp_endpoint()}"
        publish = "{endpoint}"
        rate = {RATE}
        publish_joints = true
        send_hwm = 200
        """) + nodding_agent("alice") + nodding_agent("bob"), encoding="utf-8")
    proc = run_daemon(rig)
    wait_for_posture(proc, endpoint, "alice")
    return proc, endpoint


def _rate(endpoint: str, seconds: float) -> tuple[float, int]:
    """Postures per second seen by a keep-all subscriber, and its sequence gaps."""
    with Subscriber.recorder(endpoint, agents=["alice"], topics=("posture",)) as sub:
        first = sub.recv(5.0)
        if first is None:
            raise RuntimeError("no posture")
        last, t0 = first, time.monotonic()
        count = 0
        while time.monotonic() - t0 < seconds:
            msg = sub.recv(0.5)
            if msg is not None:
                count += 1
                last = msg
        span = (last.stamps.publish_ns - first.stamps.publish_ns) / 1e9
        return count / span, sum(sub.gaps.values())


def _stuck(endpoint: str, count: int) -> list[zmq.Socket]:
    ctx = zmq.Context.instance()
    out = []
    for _ in range(count):
        s = ctx.socket(zmq.SUB)
        s.linger = 0
        s.rcvhwm = 10
        s.setsockopt(zmq.RCVBUF, 4096)
        s.setsockopt(zmq.SUBSCRIBE, b"")
        s.connect(endpoint)
        out.append(s)
    return out


def measure(seconds: float) -> dict:
    with tempfile.TemporaryDirectory(prefix="mocapd-bp-") as tmp:
        proc, endpoint = _start_daemon(Path(tmp))
        try:
            baseline, baseline_gaps = _rate(endpoint, seconds)
            stuck = _stuck(endpoint, 3)
            try:
                time.sleep(3.0)  # the stuck subscribers' buffers fill
                rss_filled = _rss_kib(proc.pid)
                during, during_gaps = _rate(endpoint, seconds)
                rss_later = _rss_kib(proc.pid)
            finally:
                for s in stuck:
                    s.close()
            [one] = _stuck(endpoint, 1)
            ages = []
            try:
                time.sleep(1.0)
                with Subscriber(endpoint, agents=["alice"], conflate=True) as sub:
                    t0 = time.monotonic()
                    while time.monotonic() - t0 < seconds:
                        time.sleep(0.03)  # a slow reader: 30 ms per read
                        msg = sub.recv(0.5)
                        if msg is not None and msg.kind == "posture":
                            ages.append(msg.age_ns / 1e6)
            finally:
                one.close()
        finally:
            stop([proc])
    return {
        "configured_rate_hz": RATE,
        "rate_hz": round(baseline, 1), "gaps": baseline_gaps,
        "rate_with_3_stuck_subscribers_hz": round(during, 1),
        "gaps_with_3_stuck_subscribers": during_gaps,
        "rss_growth_kib_with_3_stuck_subscribers": rss_later - rss_filled,
        "measured_over_s": seconds,
        "conflate_age_ms": {
            "reads": len(ages),
            "median": round(float(np.median(ages)), 2) if ages else None,
            "p90": round(float(np.percentile(ages, 90)), 2) if ages else None,
        },
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(result_path("backpressure")))
    parser.add_argument("--seconds", type=float, default=3.0)
    args = parser.parse_args(argv)
    result = measure(args.seconds)
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
