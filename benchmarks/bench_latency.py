"""Latency of the daemon on loopback with a simulated 12-bird flock.

A ``FlockSimulator`` (12 birds, group mode, 115200 baud) runs in this process on a pty,
``mocapd run`` in a subprocess, a keep-all ``Subscriber`` in a third process (as a real
client: not sharing a Python interpreter with the simulator). Measured per posture:

- ``end_to_end``: from the simulator's write of the frame's last bytes to the pty (its
  tap's time stamp, the latest write before the daemon's ``receive_ns``) to the moment
  the client holds the decoded posture (one host: one monotonic clock);
- ``daemon``: ``publish_ns - receive_ns`` (the daemon's own stamps: hand-over, live-mocap
  solve, blend, FK, encode);
- publish jitter: the spread of the intervals between consecutive postures against the
  spread of the frames' receive intervals (the device's own jitter);
- the daemon's CPU share at the device's full rate, from ``/proc/<pid>/stat``.

Run: ``.venv/bin/python benchmarks/bench_latency.py [--seconds S] [--out FILE]``.
Writes ``benchmarks/results/latest/latency.json``. Figures depend on the machine's load.
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import ctypes
import json
import os
import platform
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
from _results import result_path

from mocapd.mocap.calibration import Calibration
from mocapd.mocap.placement import load_profile
from mocapd.protocol import Subscriber
from mocapd.simulators.flock import FlockSimulator
from mocapd.simulators.pty_server import Direction

HERE = Path(__file__).resolve().parent
BIRDS = 12
#: where the time goes, between the daemon's stamps and this process holding the posture
STAGES = {
    "decode (receive -> decode)": ("receive", "decode"),
    "hand-over + solve (decode -> solve)": ("decode", "solve"),
    "blend + FK (solve -> blend)": ("solve", "blend"),
    "encode prep (blend -> publish)": ("blend", "publish"),
    "transport + decode in subscriber (publish -> held)": ("publish", "held"),
}


class WriteLog:
    """The simulator tap: monotonic times of every chunk written towards the host."""

    def __init__(self) -> None:
        self.times: list[int] = []
        self._lock = threading.Lock()

    def __call__(self, direction: Direction, data: bytes, t_ns: int) -> None:
        if direction == Direction.DEVICE_TO_HOST:
            with self._lock:
                self.times.append(t_ns)

    def last_before(self, t_ns: int) -> int | None:
        with self._lock:
            i = bisect.bisect_right(self.times, t_ns) - 1
            return self.times[i] if i >= 0 else None


def _free_tcp_endpoint() -> str:
    """A loopback TCP endpoint on a port that is free now (the issue measures loopback)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return f"tcp://127.0.0.1:{probe.getsockname()[1]}"


def _die_with_parent() -> None:
    """In the child: get SIGTERM when the benchmark dies, even by SIGKILL (Linux)."""
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _rig(tmp: Path, port: str, control: str, publish: str) -> Path:
    profile = load_profile("default-12")
    Calibration(segments=profile.segments, offsets=np.tile([1.0, 0, 0, 0], (BIRDS, 1)),
                location_offset=np.zeros(3), pelvis_height=1.0).save(tmp / "cal.json")
    rig = tmp / "rig.toml"
    rig.write_text(textwrap.dedent(f"""
        [daemon]
        control = "{control}"
        publish = "{publish}"
        publish_sensors = false
        [[devices]]
        name = "flock"
        model = "flock"
        [devices.link]
        port = "{port}"
        [devices.settings]
        birds = {BIRDS}
        point_wait_s = 0.05
        autoconfig_wait_s = 0.15
        status_wait_s = 0.05
        command_wait_s = 0.0
        [[agents]]
        name = "alice"
        [[agents.actions]]
        kind = "live-mocap"
        name = "live"
        start = true
        duration = 0.0
        [agents.actions.params]
        calibration = "cal.json"
        tracker_axes = ["+z", "-x", "-y"]
        """), encoding="utf-8")
    return rig


def _cpu_ticks(pid: int) -> int:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime + stime


def _stats(values_us: list[float]) -> dict[str, float]:
    a = np.asarray(values_us)
    return {"samples": int(a.size), "median_us": round(float(np.median(a)), 1),
            "p90_us": round(float(np.percentile(a, 90)), 1),
            "p99_us": round(float(np.percentile(a, 99)), 1),
            "max_us": round(float(a.max()), 1)}


def subscribe(endpoint: str, seconds: float) -> int:
    """The client process: a keep-all subscriber that prints, per frame-driven posture,
    its stamps and the time it held the decoded posture (one JSON object on stdout)."""
    rows = []
    with Subscriber.recorder(endpoint, agents=["alice"], topics=("posture",)) as sub:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # the stream has started
            msg = sub.recv(0.5)
            if msg is not None and msg.stamps.receive_ns is not None:
                break
        warm = time.monotonic() + 1.0
        while time.monotonic() < warm:
            sub.recv(0.1)
        print("ready", flush=True)
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            msg = sub.recv(0.5)
            if msg is None or msg.stamps.receive_ns is None:
                continue
            held = time.monotonic_ns()
            s = msg.stamps
            rows.append([s.receive_ns, s.decode_ns, s.solve_ns, s.blend_ns, s.publish_ns, held])
        gaps = int(sum(sub.gaps.values()))
    print(json.dumps({"rows": rows, "gaps": gaps}), flush=True)
    return 0


def measure(seconds: float) -> dict:
    tap = WriteLog()
    sim = FlockSimulator(birds=BIRDS, autoconfig_s=0.05, tap=tap).start()
    tmp = Path(tempfile.mkdtemp(prefix="mocapd-bench-"))
    control, publish = _free_tcp_endpoint(), _free_tcp_endpoint()
    proc = subprocess.Popen([sys.executable, "-m", "mocapd", "run", "--config",
                             str(_rig(tmp, sim.path, control, publish))],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_die_with_parent)
    client = subprocess.Popen([sys.executable, __file__, "--subscriber", publish,
                               "--seconds", str(seconds)],
                              stdout=subprocess.PIPE, text=True, preexec_fn=_die_with_parent)
    try:
        assert client.stdout is not None
        if client.stdout.readline().strip() != "ready":
            raise RuntimeError(proc.stderr.read() if proc.poll() is not None
                               else "the subscriber never saw a posture")
        hz = os.sysconf("SC_CLK_TCK")
        cpu0, t0 = _cpu_ticks(proc.pid), time.monotonic()
        out = json.loads(client.stdout.readline())
        cpu = (_cpu_ticks(proc.pid) - cpu0) / hz / (time.monotonic() - t0)
        client.wait(10)
    finally:
        if client.poll() is None:
            client.kill()
        proc.terminate()
        proc.wait(10)
        sim.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    gaps = out["gaps"]
    end_to_end, daemon, publish, receive = [], [], [], []
    stages: dict[str, list[float]] = {k: [] for k in STAGES}
    for receive_ns, decode_ns, solve_ns, blend_ns, publish_ns, held in out["rows"]:
        written = tap.last_before(receive_ns)
        if written is not None:
            end_to_end.append((held - written) / 1e3)
        daemon.append((publish_ns - receive_ns) / 1e3)
        marks = {"receive": receive_ns, "decode": decode_ns, "solve": solve_ns,
                 "blend": blend_ns, "publish": publish_ns, "held": held}
        for name, (a, b) in STAGES.items():
            if marks[a] is not None and marks[b] is not None:
                stages[name].append((marks[b] - marks[a]) / 1e3)
        publish.append(publish_ns)
        receive.append(receive_ns)
    pub_iv = np.diff(np.asarray(publish)) / 1e3
    rcv_iv = np.diff(np.asarray(receive)) / 1e3
    return {
        "benchmark": "latency",
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "device": f"simulated flock, {BIRDS} birds, group mode, 115200 baud",
        "transport": "ZeroMQ over loopback TCP (127.0.0.1)",
        "seconds": seconds,
        "postures": len(publish),
        "posture_rate_hz": round(len(publish) / seconds, 1),
        "sequence_gaps": gaps,
        "end_to_end_sim_write_to_decoded_posture": _stats(end_to_end),
        "daemon_receive_to_publish": _stats(daemon),
        "stages_median_us": {k: round(float(np.median(v)), 1) for k, v in stages.items()
                             if v},
        "publish_interval_us": {"mean": round(float(pub_iv.mean()), 1),
                                "std": round(float(pub_iv.std()), 1)},
        "receive_interval_us": {"mean": round(float(rcv_iv.mean()), 1),
                                "std": round(float(rcv_iv.std()), 1)},
        "publish_jitter_us": round(float(np.std(pub_iv - rcv_iv)), 1),
        "daemon_cpu_share_of_one_core": round(cpu, 3),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--out", type=Path, default=result_path("latency"))
    parser.add_argument("--subscriber", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.subscriber:
        return subscribe(args.subscriber, args.seconds)
    result = measure(args.seconds)
    text = json.dumps(result, indent=2)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
