"""Benchmark of control floods: the posture rate and freshness of a daemon driven by a
simulated Flock of Birds (12 birds, 103 Hz) while a local client floods its control
socket, one op after the other.

Each flood runs in a process of its own (so the measuring process does not share its
interpreter lock): 3,000 pipelined ``get_skeleton``, ``list_actions``, ``status``,
``list_agents`` and ``modify_action`` requests whose replies are read, and 20,000
``get_skeleton`` requests that are never read. Meanwhile a keep-all subscriber counts the
postures (rate; the device's own rate comes from the ``status`` messages' frame
counters) and a CONFLATE subscriber looks every 10 ms at the newest posture it has
(freshness: its age then, whether a new one came or not). The live-mocap action drives
the agent, so a posture follows each device frame when nothing chokes the loop.

The tests (``tests/daemon/test_daemon_control_flood.py``) check what holds on any
machine (every iteration publishes, one reply per request, the queue bound); the
wall-clock figures are measured here. ``--source DIR`` runs the daemon from another
source tree (e.g. ``git archive`` of an older commit, laid out as installed) to
measure before/after on the same machine.

Run: ``.venv/bin/python benchmarks/bench_control_flood.py [--out FILE] [--seconds S]``.
Prints a JSON object; with ``--out`` (default ``benchmarks/results/latest/control_flood.json``)
also writes it there.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
from _daemon import (
    die_with_parent,
    flock_simulator,
    free_tcp_endpoint,
    live_mocap_agent,
    run_daemon,
    stop,
)
from _results import result_path

from mocapd.protocol import ControlClient, Subscriber

HERE = Path(__file__).resolve().parent

FLOODS = [
    # name, op, arguments, requests, whether the flooder reads the replies
    ("get_skeleton", "get_skeleton", {"agent": "alice"}, 3000, True),
    ("get_skeleton_unread", "get_skeleton", {"agent": "alice"}, 20000, False),
    ("list_actions", "list_actions", {"agent": "alice"}, 3000, True),
    ("status", "status", {}, 3000, True),
    ("list_agents", "list_agents", {}, 3000, True),
    ("modify_action", "modify_action", {"agent": "alice", "action": "live", "weight": 1.0},
     3000, True),
]

FLOODER = textwrap.dedent("""
    import json, sys, time
    import msgpack, zmq
    endpoint, op, args, n, read, seconds = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), \\
        int(sys.argv[4]), sys.argv[5] == "1", float(sys.argv[6])
    ctx = zmq.Context()
    s = ctx.socket(zmq.DEALER)
    s.sndhwm = 0
    s.rcvhwm = 0
    s.linger = 0
    s.connect(endpoint)
    print("ready", flush=True)
    t0 = time.monotonic()
    for i in range(n):
        s.send_multipart([b"", msgpack.packb({"op": op, "id": i, **args})])
    sent = time.monotonic() - t0
    replies = busy = 0
    drained = None
    if read:
        while replies < n and time.monotonic() - t0 < seconds:
            if s.poll(100):
                _, frame = s.recv_multipart()
                replies += 1
                busy += msgpack.unpackb(frame, raw=False).get("error", {}).get("code") == "busy"
        if replies == n:
            drained = time.monotonic() - t0
    else:
        time.sleep(seconds)
    print(json.dumps({"sent_s": round(sent, 3), "replies": replies, "busy": busy,
                      "all_replies_after_s": None if drained is None else round(drained, 2)}),
          flush=True)
""")


def _env(source: Path | None) -> dict[str, str]:
    env = dict(os.environ)
    if source is not None:
        env["PYTHONPATH"] = str(source)
    return env


#: the children run outside the checkout, so that ``--source`` is what they import
CHILD_CWD = tempfile.gettempdir()


def _start(tmp: Path, source: Path | None) -> tuple[list[subprocess.Popen], str, str]:
    sim, port = flock_simulator(12, env=_env(source), cwd=CHILD_CWD)
    ctl, pub = free_tcp_endpoint(), free_tcp_endpoint()
    rig = tmp / "rig.toml"
    rig.write_text(textwrap.dedent(f"""
        [daemon]
        control = "{ctl}"
        publish = "{pub}"
        rate = 60.0
        status_interval = 0.5
        calibration_window = 0.3

        [[devices]]
        name = "flock"
        model = "flock"
        [devices.link]
        port = "{port}"
        [devices.settings]
        birds = 12
        """) + live_mocap_agent(), encoding="utf-8")
    daemon = run_daemon(rig, env=_env(source), cwd=CHILD_CWD)
    deadline = time.monotonic() + 120
    with ControlClient(ctl, timeout=5.0) as client:
        while True:
            if daemon.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the daemon did not stream: {daemon.stderr.read()}")
            with contextlib.suppress(Exception):
                if client.list_devices()[0]["state"] == "streaming":
                    break
            time.sleep(0.2)
        client.calibrate("alice")  # the still pose: done after the window, then live runs
        while True:
            if time.monotonic() > deadline:
                raise RuntimeError("the live action did not start")
            actions = client.list_actions("alice")["actions"]
            if any(a["name"] == "live" and a["state"] == "active" for a in actions):
                break
            time.sleep(0.2)
    return [daemon, sim], ctl, pub


class Probe:
    """Postures (keep-all), their freshness (CONFLATE, read every 10 ms) and the device's
    frame counter (status), recorded in background threads between start and stop."""

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self._stop = threading.Event()
        self.postures: list[int] = []
        self.ages_ms: list[float] = []
        self.frames: list[tuple[int, int]] = []  # (publish_ns, device frames)
        self._threads = [threading.Thread(target=f, daemon=True)
                         for f in (self._count, self._fresh, self._status)]

    def _count(self) -> None:
        with Subscriber.recorder(self.endpoint, agents=["alice"], topics=("posture",)) as sub:
            while not self._stop.is_set():
                msg = sub.recv(0.1)
                if msg is not None and self._measuring:
                    self.postures.append(msg.stamps.publish_ns)

    def _fresh(self) -> None:
        """Every 10 ms: how old the newest posture this reader has is (a new one if one
        came, else the last one: no posture for a while is stale data for a viewer)."""
        newest = None
        with Subscriber(self.endpoint, agents=["alice"], topics=("posture",),
                        conflate=True) as sub:
            while not self._stop.is_set():
                time.sleep(0.01)
                msg = sub.recv(0.0)
                if msg is not None and msg.stamps.publish_ns:
                    newest = msg.stamps.publish_ns
                if newest is not None and self._measuring:
                    self.ages_ms.append((time.monotonic_ns() - newest) / 1e6)

    def _status(self) -> None:
        with Subscriber(self.endpoint, topics=("status",)) as sub:
            while not self._stop.is_set():
                msg = sub.recv(0.1)
                if msg is not None and msg.kind == "status" and self._measuring:
                    self.frames.append((msg.body.stamps.publish_ns, msg.body.devices[0].frames))

    _measuring = False

    def __enter__(self) -> Probe:
        for t in self._threads:
            t.start()
        time.sleep(1.0)  # subscribed
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(5)

    def window(self, seconds: float) -> dict:
        self.postures, self.ages_ms, self.frames = [], [], []
        self._measuring = True
        t0 = time.monotonic()
        time.sleep(seconds)
        self._measuring = False
        span = time.monotonic() - t0
        rate = len(self.postures) / span
        device = None
        if len(self.frames) >= 2:
            (t_a, f_a), (t_b, f_b) = self.frames[0], self.frames[-1]
            device = (f_b - f_a) / ((t_b - t_a) / 1e9)
        ages = self.ages_ms
        return {
            "posture_rate_hz": round(rate, 1),
            "device_rate_hz": None if device is None else round(device, 1),
            "postures_per_device_frame": None if not device else round(rate / device, 3),
            "freshness_ms": {
                "reads": len(ages),
                "median": round(float(np.median(ages)), 1) if ages else None,
                "p90": round(float(np.percentile(ages, 90)), 1) if ages else None,
                "max": round(float(np.max(ages)), 1) if ages else None,
            },
        }


def _flood(ctl: str, probe: Probe, flood: tuple, seconds: float, source: Path | None
           ) -> dict:
    name, op, args, n, read = flood
    proc = subprocess.Popen([sys.executable, "-c", FLOODER, ctl, op, json.dumps(args), str(n),
                             "1" if read else "0", str(max(seconds, 60.0) if read else seconds)],
                            stdout=subprocess.PIPE, text=True, env=_env(source),
                            cwd=CHILD_CWD, preexec_fn=die_with_parent)
    assert proc.stdout.readline().strip() == "ready"
    figures = probe.window(seconds)
    try:
        out, _ = proc.communicate(timeout=120)
        figures["flooder"] = json.loads(out.strip().splitlines()[-1])
    except (subprocess.TimeoutExpired, IndexError, json.JSONDecodeError):
        proc.kill()
        figures["flooder"] = {"error": "no report"}
    return {"flood": name, "op": op, "requests": n, "replies_read": read, **figures}


def _recovered(probe: Probe, quiet_rate: float, timeout: float = 180.0) -> float:
    """Seconds until the posture rate is back to 90 % of the quiet rate after a flood."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if probe.window(0.5)["posture_rate_hz"] >= 0.9 * quiet_rate:
            break
    return round(time.monotonic() - t0, 1)


def measure(seconds: float, source: Path | None, floods: list[tuple] = FLOODS) -> dict:
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="mocapd-flood-") as tmp:
        procs, ctl, pub = _start(Path(tmp), source)
        try:
            with Probe(pub) as probe:
                quiet = probe.window(seconds)
                results = []
                for flood in floods:
                    result = _flood(ctl, probe, flood, seconds, source)
                    result["recovered_after_s"] = _recovered(probe, quiet["posture_rate_hz"])
                    results.append(result)
        finally:
            stop(procs)
    return {
        "source": "this checkout" if source is None else str(source),
        "window_s": seconds,
        "load_average_1_5_15": {"before": [round(x, 2) for x in load_before],
                                "after": [round(x, 2) for x in os.getloadavg()]},
        "cpus": os.cpu_count(),
        "quiet": quiet,
        "floods": results,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(result_path("control_flood")))
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--only", default=None, metavar="NAME,...",
                        help="these floods only (" + ", ".join(f[0] for f in FLOODS) + ")")
    parser.add_argument("--source", type=Path, default=None,
                        help="run the daemon and simulator from this tree (its mocapd/ with "
                             "protocol/, drivers/, simulators/ inside, as installed)")
    args = parser.parse_args(argv)
    floods = FLOODS
    if args.only:
        names = args.only.split(",")
        floods = [f for f in FLOODS if f[0] in names]
        if len(floods) != len(names):
            parser.error(f"--only: known floods are {', '.join(f[0] for f in FLOODS)}")
    result = measure(args.seconds, args.source, floods)
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
