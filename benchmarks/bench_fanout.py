"""Fan-out: many subscribers on one daemon, and the XSUB/XPUB relay in front of several.

Each daemon (``mocapd run`` in its own process) has one agent driven by the output rate
(60 Hz: a nod and breathing, no device), so what is measured is what happens after the
posture is published. Subscribers are real ZeroMQ SUB sockets on loopback TCP, several
per client process (each process polls its sockets and stamps a frame the moment it
receives it; the frames are decoded with ``mocapd.protocol.codec.decode`` after the
measurement, so one socket's decode never delays another's stamp). Per subscriber: the
postures it got, its sequence gaps; over all: ``publish_ns`` (the daemon's stamp) to held.

1. one daemon, 1 subscriber, then the same daemon with ``--subscribers`` (50) at once:
   every subscriber must get every posture, and p99 is compared with the single one's;
2. ``--daemons`` (10) daemons behind one ``mocapd.apps.relay.Relay`` (its own process,
   libzmq's proxy) and ``--relay-subscribers`` (100) subscribers on the relay.

Run: ``.venv/bin/python benchmarks/bench_fanout.py [--seconds S] [--subscribers N]
[--daemons D] [--relay-subscribers M] [--out FILE]``. Writes
``benchmarks/results/latest/fanout.json``. Figures depend on the machine's load.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

from _daemon import die_with_parent, free_tcp_endpoint, nodding_agent, run_daemon, stop
from _results import result_path
from bench_latency import _stats

#: subscriber sockets per client process
PER_PROCESS = 10
RATE_HZ = 60.0


def _rig(tmp: Path, index: int, control: str, publish: str) -> Path:
    rig = tmp / f"rig{index}.toml"
    rig.write_text(textwrap.dedent(f"""
        [daemon]
        control = "{control}"
        publish = "{publish}"
        rate = {RATE_HZ}
        """) + nodding_agent(f"agent{index}"), encoding="utf-8")
    return rig


def clients(endpoint: str, count: int, seconds: float) -> int:
    """A client process: ``count`` SUB sockets on ``endpoint`` (postures only); prints
    ``ready`` once each got a posture, measures after a line on stdin, then one JSON
    object: per socket, its postures as ``[agent, seq, publish_ns, held_ns]``."""
    import select

    import zmq

    from mocapd.protocol.codec import decode

    ctx = zmq.Context()
    socks = []
    for _ in range(count):
        s = ctx.socket(zmq.SUB)
        s.linger = 0
        s.rcvhwm = 100_000
        s.setsockopt(zmq.SUBSCRIBE, b"posture.")
        s.connect(endpoint)
        socks.append(s)
    poller = zmq.Poller()
    for s in socks:
        poller.register(s, zmq.POLLIN)
    index = {s: i for i, s in enumerate(socks)}
    got: list[list[tuple[bytes, int]]] = [[] for _ in socks]

    def pump(timeout_ms: int, keep: bool) -> None:
        for s, _ in poller.poll(timeout_ms):
            while True:
                try:
                    frame = s.recv(zmq.NOBLOCK)
                except zmq.Again:
                    break
                if keep:
                    got[index[s]].append((frame, time.monotonic_ns()))
                else:
                    got[index[s]].append((b"", 0))

    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not all(got):
        pump(200, False)
    print("ready" if all(got) else "not ready", flush=True)
    while not select.select([sys.stdin], [], [], 0)[0]:
        pump(50, False)
    sys.stdin.readline()
    got = [[] for _ in socks]
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        pump(100, True)
    out = []
    for rows in got:
        mine = []
        for frame, held in rows:
            msg = decode(frame).message
            mine.append([msg.agent, msg.seq, msg.stamps.publish_ns, held])
        out.append(mine)
    print(json.dumps(out), flush=True)
    for s in socks:
        s.close()
    ctx.term()
    return 0


def relay_main(upstream: str, bind: str) -> int:
    """The relay process: ``Relay(upstream, bind)`` until stdin closes."""
    from mocapd.apps.relay import Relay

    relay = Relay(upstream.split(","), bind).start()
    print("ready", flush=True)
    sys.stdin.read()
    relay.stop()
    return 0


def _child(*args: str, stdout: int | None = subprocess.PIPE) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, __file__, *args], stdin=subprocess.PIPE,
                            stdout=stdout, text=True, preexec_fn=die_with_parent)


def _daemons(tmp: Path, count: int) -> tuple[list[subprocess.Popen], list[str]]:
    procs, endpoints = [], []
    for i in range(count):
        control, publish = free_tcp_endpoint(), free_tcp_endpoint()
        procs.append(run_daemon(_rig(tmp, i, control, publish), stderr=subprocess.DEVNULL))
        endpoints.append(publish)
    return procs, endpoints


def _run_clients(endpoint: str, subscribers: int, seconds: float) -> list[list[list]]:
    """Start the client processes, measure ``seconds`` in all of them at once."""
    sizes = [PER_PROCESS] * (subscribers // PER_PROCESS)
    if subscribers % PER_PROCESS:
        sizes.append(subscribers % PER_PROCESS)
    procs = [_child("--clients", endpoint, str(n), "--seconds", str(seconds)) for n in sizes]
    try:
        for p in procs:
            assert p.stdout is not None
            if p.stdout.readline().strip() != "ready":
                raise RuntimeError("a subscriber got no posture within 60 s")
        for p in procs:
            assert p.stdin is not None
            p.stdin.write("go\n")
            p.stdin.flush()
        rows: list[list[list]] = []
        for p in procs:
            assert p.stdout is not None
            rows += json.loads(p.stdout.readline())
    finally:
        stop(procs)
    return rows


def _report(rows: list[list[list]]) -> dict:
    """Per subscriber: postures and gaps; over all: publish -> held, and how many postures
    published while every subscriber measured (per agent, from the latest first to the
    earliest last sequence number any subscriber saw) some subscriber did not get."""
    latencies, counts, gaps = [], [], 0
    seen: list[dict[str, set[int]]] = []
    for mine in rows:
        by_agent: dict[str, set[int]] = {}
        for agent, seq, publish_ns, held in mine:
            latencies.append((held - publish_ns) / 1e3)
            by_agent.setdefault(agent, set()).add(seq)
        for seqs in by_agent.values():
            gaps += max(seqs) - min(seqs) + 1 - len(seqs)
        counts.append(len(mine))
        seen.append(by_agent)
    agents = set().union(*seen)
    missed = 0
    for agent in agents:
        lo = max(min(s.get(agent, {0})) for s in seen)
        hi = min(max(s.get(agent, {-1})) for s in seen)
        window = set(range(lo, hi + 1))
        missed += sum(len(window - s.get(agent, set())) for s in seen)
    return {"subscribers": len(rows), "postures_per_subscriber_min": min(counts),
            "postures_per_subscriber_max": max(counts), "sequence_gaps": int(gaps),
            "missed_in_shared_window": int(missed), "publish_to_held": _stats(latencies)}


def measure(seconds: float, subscribers: int, daemons: int, relay_subscribers: int) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="mocapd-fanout-"))
    result: dict = {"benchmark": "fanout", "python": platform.python_version(),
                    "cpus": os.cpu_count(), "seconds": seconds, "posture_rate_hz": RATE_HZ,
                    "transport": "ZeroMQ over loopback TCP (127.0.0.1)",
                    "subscribers_per_client_process": PER_PROCESS}
    try:
        procs, endpoints = _daemons(tmp, 1)
        try:
            result["load_average_single"] = list(os.getloadavg())
            result["one_daemon_1_subscriber"] = _report(_run_clients(endpoints[0], 1,
                                                                     seconds))
            result["load_average_many"] = list(os.getloadavg())
            result[f"one_daemon_{subscribers}_subscribers"] = _report(
                _run_clients(endpoints[0], subscribers, seconds))
        finally:
            stop(procs)
        one = result["one_daemon_1_subscriber"]["publish_to_held"]
        many = result[f"one_daemon_{subscribers}_subscribers"]["publish_to_held"]
        result["p99_many_over_single"] = round(many["p99_us"] / one["p99_us"], 2)
        if daemons:
            procs, endpoints = _daemons(tmp, daemons)
            relay = _child("--relay", ",".join(endpoints), (bind := free_tcp_endpoint()))
            try:
                assert relay.stdout is not None
                if relay.stdout.readline().strip() != "ready":
                    raise RuntimeError("the relay did not start")
                result["load_average_relay"] = list(os.getloadavg())
                result[f"relay_{daemons}_daemons_{relay_subscribers}_subscribers"] = _report(
                    _run_clients(bind, relay_subscribers, seconds))
            finally:
                with contextlib.suppress(OSError):
                    assert relay.stdin is not None
                    relay.stdin.close()
                stop([relay, *procs])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--subscribers", type=int, default=50)
    parser.add_argument("--daemons", type=int, default=10, help="behind the relay (0: none)")
    parser.add_argument("--relay-subscribers", type=int, default=100)
    parser.add_argument("--out", type=Path, default=result_path("fanout"))
    parser.add_argument("--clients", nargs=2, metavar=("ENDPOINT", "N"), help=argparse.SUPPRESS)
    parser.add_argument("--relay", nargs=2, metavar=("UPSTREAM", "BIND"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.clients:
        return clients(args.clients[0], int(args.clients[1]), args.seconds)
    if args.relay:
        return relay_main(*args.relay)
    for name in ("subscribers", "relay_subscribers"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1")
    result = measure(args.seconds, args.subscribers, args.daemons, args.relay_subscribers)
    text = json.dumps(result, indent=2)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
