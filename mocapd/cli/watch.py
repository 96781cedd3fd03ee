"""``mocapd watch``: a live view of a daemon's postures and status.

Once per second: per agent the posture rate, sequence gaps, the latency of each stage of
the data path (receive -> decode -> solve -> blend -> publish, then the age at this
subscriber) as median and p99, and the actions with their weights; per device its state,
rate and faults (from the ``status`` topic). ``--json`` prints the same as one JSON
object per line, for scripts. :class:`WatchStats` is the aggregator (``mocapd demo`` uses
it for its rate line too).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mocapd.cli._common import endpoint, fail, positive_float, positive_seconds
from mocapd.protocol.schema import PostureMessage, StatusMessage

COMMAND = "watch"
HELP = "live view of a daemon's postures and status: rates, per-stage latency, gaps, devices"
DESCRIPTION = """\
Subscribe to a daemon's data socket and print, once per second, per agent the posture
rate, the sequence gaps, the latency of each stage (receive->decode->solve->blend->publish
and the age of the postures at this subscriber, median and p99 in milliseconds) and the
actions with their weights, and per device its state, rate and faults.

--json prints one JSON object per second instead (one line each; see docs/cli.md).
Ages are valid when the daemon runs on this host (monotonic clock).

exit codes: 0 messages were received, 1 nothing arrived, 2 bad usage."""

#: Stage name -> (start stamp, end stamp); ``age`` ends at the subscriber's reception.
STAGES: dict[str, tuple[str, str]] = {
    "receive_decode": ("receive_ns", "decode_ns"),
    "decode_solve": ("decode_ns", "solve_ns"),
    "solve_blend": ("solve_ns", "blend_ns"),
    "blend_publish": ("blend_ns", "publish_ns"),
    "age": ("publish_ns", "received_ns"),
    "receive_to_subscriber": ("receive_ns", "received_ns"),
}


@contextlib.contextmanager
def sigterm_as_ctrl_c() -> Iterator[None]:
    """Within the block, SIGTERM raises KeyboardInterrupt like Ctrl-C, so that a command
    stopped by a service manager finishes its job cleanly (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--endpoint", type=endpoint, default="tcp://127.0.0.1:7701", metavar="EP",
                        help="the daemon's data (publish) endpoint (default %(default)s)")
    parser.add_argument("--agent", action="append", default=None, metavar="A",
                        help="watch only this agent (repeatable; default: every agent)")
    parser.add_argument("--json", action="store_true",
                        help="one JSON object per second on stdout instead of the text view")
    parser.add_argument("--seconds", type=positive_seconds, default=None,
                        help="stop after this many seconds (default: until Ctrl-C)")
    parser.add_argument("--interval", type=positive_float, default=1.0,
                        help="seconds between two reports (default 1)")
    parser.add_argument("--curve", default=None, metavar="DIR",
                        help="CURVE key folder (mocapd keys) for a daemon off loopback")


def _summary(values: list[int]) -> dict[str, float] | None:
    """Median and p99 in milliseconds of nanosecond durations (None if there are none)."""
    if not values:
        return None
    ms = np.asarray(values, dtype=np.float64) / 1e6
    median, p99 = np.percentile(ms, [50.0, 99.0])
    return {"median": round(float(median), 4), "p99": round(float(p99), 4),
            "max": round(float(ms.max()), 4), "n": int(ms.size)}


@dataclass
class _AgentWindow:
    """One agent's numbers since the last report."""

    postures: int = 0
    gaps: int = 0
    latencies: dict[str, list[int]] = field(default_factory=lambda: {s: [] for s in STAGES})
    actions: list[dict[str, Any]] = field(default_factory=list)
    last_seq: int | None = None


class WatchStats:
    """Aggregates postures and status messages into per-interval reports.

    :meth:`add` takes :class:`~mocapd.protocol.Message` objects; :meth:`report` returns
    the JSON-able report of the interval since the previous call and starts a new one.
    Gaps are counted from the sequence numbers of each agent's postures (``gaps`` in the
    window, ``gaps_total`` since the start); restarts of the publisher are counted too.
    """

    def __init__(self, now: float | None = None) -> None:
        self.started = time.monotonic() if now is None else now
        self._window_start = self.started
        self._agents: dict[str, _AgentWindow] = {}
        self.totals: Counter[str] = Counter()
        self.gaps_total: Counter[str] = Counter()
        self.restarts: Counter[str] = Counter()
        self.status: StatusMessage | None = None
        self._status_at: float | None = None
        self.messages = 0

    def add(self, message: Any) -> None:
        """Count one received message (postures and status; others only in ``messages``)."""
        self.messages += 1
        body = message.body
        if isinstance(body, PostureMessage):
            self._add_posture(body, message.received_ns)
        elif isinstance(body, StatusMessage):
            self.status = body
            self._status_at = time.monotonic()

    def _add_posture(self, body: PostureMessage, received_ns: int) -> None:
        window = self._agents.get(body.agent)
        if window is None:
            window = self._agents[body.agent] = _AgentWindow()
        last_seq = window.last_seq
        if last_seq is not None:
            if body.seq > last_seq + 1:
                window.gaps += body.seq - last_seq - 1
                self.gaps_total[body.agent] += body.seq - last_seq - 1
            elif body.seq <= last_seq:
                self.restarts[body.agent] += 1
        window.last_seq = body.seq
        window.postures += 1
        self.totals[body.agent] += 1
        stamps = body.stamps
        for stage, (start, end) in STAGES.items():
            a = getattr(stamps, start)
            b = received_ns if end == "received_ns" else getattr(stamps, end)
            if a is not None and b is not None:
                window.latencies[stage].append(b - a)
        window.actions = [{"name": a.name, "kind": a.kind, "state": a.state,
                           "weight": round(float(a.weight), 4)} for a in body.actions]

    def report(self, now: float | None = None) -> dict[str, Any]:
        """The report of the interval that ends now; a new interval starts."""
        now = time.monotonic() if now is None else now
        span = max(now - self._window_start, 1e-9)
        agents: dict[str, Any] = {}
        for name, window in sorted(self._agents.items()):
            agents[name] = {
                "rate_hz": round(window.postures / span, 2),
                "postures": window.postures,
                "postures_total": self.totals[name],
                "gaps": window.gaps,
                "gaps_total": self.gaps_total[name],
                "restarts": self.restarts[name],
                "latency_ms": {stage: _summary(values)
                               for stage, values in window.latencies.items()},
                "actions": window.actions,
            }
            self._agents[name] = _AgentWindow(last_seq=window.last_seq, actions=window.actions)
        out: dict[str, Any] = {
            "t": round(now - self.started, 3),
            "interval_s": round(span, 3),
            "messages": self.messages,
            "agents": agents,
            "devices": {},
            "daemon": None,
        }
        if self.status is not None:
            status = self.status
            out["devices"] = {d.name: {"model": d.model, "state": d.state,
                                       "rate_hz": round(d.rate_hz, 2), "frames": d.frames,
                                       "faults": dict(d.faults),
                                       "last_frame_age_s": d.last_frame_age_s}
                              for d in status.devices}
            daemon = status.daemon
            out["daemon"] = {"uptime_s": daemon.uptime_s,
                             "loop_rate_hz": round(daemon.loop_rate_hz, 2),
                             "dropped": daemon.dropped, "late": daemon.late,
                             "warm_ups": daemon.warm_ups,
                             "status_age_s": None if self._status_at is None
                             else round(now - self._status_at, 3)}
        self._window_start = now
        return out


def _ms(summary: dict[str, float] | None) -> str:
    return "-" if summary is None else f"{summary['median']:.2f}/{summary['p99']:.2f}"


def format_report(report: dict[str, Any]) -> str:
    """The text view of one report (several lines)."""
    lines = [f"[{report['t']:8.1f} s]"]
    if not report["agents"] and not report["devices"]:
        lines.append("  (nothing received yet)")
    for name, agent in report["agents"].items():
        lat = agent["latency_ms"]
        lines.append(
            f"  agent {name}: {agent['rate_hz']:.1f} postures/s, gaps {agent['gaps']} "
            f"({agent['gaps_total']} total)")
        lines.append(
            "    latency ms median/p99: "
            + ", ".join(f"{stage.replace('_', '->')} {_ms(lat[stage])}"
                        for stage in ("receive_decode", "decode_solve", "solve_blend",
                                      "blend_publish", "age")))
        if agent["actions"]:
            lines.append("    actions: " + ", ".join(
                f"{a['name']}({a['kind']}) {a['state']} w={a['weight']:.2f}"
                for a in agent["actions"]))
    for name, device in report["devices"].items():
        faults = ", ".join(f"{k}={v}" for k, v in sorted(device["faults"].items())) or "none"
        lines.append(f"  device {name} ({device['model']}): {device['state']}, "
                     f"{device['rate_hz']:.1f} frames/s, {device['frames']} frames, "
                     f"faults: {faults}")
    if report.get("errors"):
        lines.append("  bad messages dropped: " + ", ".join(
            f"{k}={v}" for k, v in sorted(report["errors"].items())))
    if report["daemon"]:
        d = report["daemon"]
        lines.append(f"  daemon: loop {d['loop_rate_hz']:.1f}/s, dropped {d['dropped']}, "
                     f"late {d['late']}, warm-ups {d['warm_ups']}, up {d['uptime_s']:.0f} s")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import zmq

    from mocapd.protocol import Subscriber
    from mocapd.protocol.schema import ProtocolError

    if args.interval <= 0:
        return fail("--interval must be positive", 2)
    try:
        sub = Subscriber(args.endpoint, agents=args.agent,
                         topics=("posture", "skeleton", "status"), curve=args.curve)
    except (ValueError, ProtocolError, OSError, zmq.ZMQError) as exc:
        return fail(f"cannot subscribe to {args.endpoint}: {exc}", 2)
    stats = WatchStats()
    deadline = None if args.seconds is None else stats.started + args.seconds
    next_report = stats.started + args.interval
    try:
        with sigterm_as_ctrl_c(), sub:
            while True:
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    break
                if now >= next_report:
                    _emit(_with_errors(stats.report(now), sub), args.json)
                    next_report += args.interval
                    continue
                wake = next_report if deadline is None else min(next_report, deadline)
                message = sub.recv(timeout=max(0.0, wake - now))
                if message is not None:
                    stats.add(message)
    except KeyboardInterrupt:
        pass
    _emit(_with_errors(stats.report(), sub), args.json)
    if sub.errors:
        print(f"mocapd watch: bad messages dropped: {dict(sub.errors)}", file=sys.stderr)
    if not stats.messages:
        return fail(f"no message received from {args.endpoint}", 1)
    return 0


def _with_errors(report: dict[str, Any], sub: Any) -> dict[str, Any]:
    """The report with the subscriber's counts of bad frames dropped, by field."""
    report["errors"] = dict(sub.errors)
    return report


def _emit(report: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(report, separators=(",", ":")), flush=True)
    else:
        print(format_report(report), flush=True)
