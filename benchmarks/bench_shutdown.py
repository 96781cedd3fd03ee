"""Benchmark: how long ``mocapd run`` takes to exit after SIGINT / SIGTERM, per device
state (the target is 0.5 s in every one).

The states, each on a simulated Flock on a pty:

- ``handshaking``: the flock's answers are all lost and the settle wait is 30 s;
- ``streaming``: a healthy flock;
- ``backoff``: the flock went silent while streaming, the watchdog fired, the device is
  probing it / waiting out a 30 s back-off;
- ``unplugged``: the port does not exist, the device waits 30 s between attempts.

The time is from the signal to the process's exit (``wait``), as a user's shell sees
it. The tests (``tests/daemon/test_daemon_signals.py``, ``tests/drivers/test_device_stop.py``)
check that the stop is event-driven; this script reports the figures, with the signal
tests' harness (``tests/support/run_daemon.py``).

Run: ``.venv/bin/python benchmarks/bench_shutdown.py [--out FILE] [--repeat N]``.
"""

from __future__ import annotations

import argparse
import json
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _results import result_path

from mocapd.simulators.faults import FaultInjector
from mocapd.simulators.flock import FlockSimulator

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))  # the harness the signal tests use

from support.run_daemon import RunningDaemon, flock_rig  # noqa: E402

STATES = ("handshaking", "streaming", "backoff", "unplugged")
#: the device state each case waits for before the signal
WAIT_FOR = {"handshaking": "initialising", "streaming": "streaming", "backoff": "resetting",
            "unplugged": "waiting_for_port"}


def measure(state: str, signum: int) -> float:
    """Seconds from the signal to the exit of ``mocapd run`` with its device in ``state``."""
    faults = FaultInjector()
    if state == "handshaking":
        faults.stall(3600.0, at=time.monotonic())
    sim = FlockSimulator(birds=1, autoconfig_s=0.05, faults=faults).start()
    with tempfile.TemporaryDirectory(prefix="mocapd-bench-") as name:
        tmp = Path(name)
        port = str(tmp / "no-such-port") if state == "unplugged" else sim.path
        device = {"handshaking": "", "streaming": "", "backoff": "watchdog = 0.2\nbackoff = [30]",
                  "unplugged": "backoff = [30]"}[state]
        settings = "point_wait_s = 30" if state == "handshaking" else ""
        control = f"ipc://{tmp}/control"
        rig = flock_rig(tmp, port, control, f"ipc://{tmp}/publish", device=device,
                        settings=settings)
        try:
            with RunningDaemon(rig, control, stdout=subprocess.DEVNULL,
                               client_timeout=1.0) as daemon:
                if state == "backoff":
                    daemon.wait_for_state("streaming")
                    faults.stall(3600.0, at=time.monotonic())
                daemon.wait_for_state(WAIT_FOR[state])
                elapsed, err = daemon.stop_by(signum, 60.0)
                if daemon.process.returncode != 0:
                    raise RuntimeError(f"exit {daemon.process.returncode}: {err}")
                return elapsed
        finally:
            sim.stop()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=result_path("shutdown"))
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)
    results: dict[str, dict[str, float]] = {}
    for state in STATES:
        for signum in (signal.SIGINT, signal.SIGTERM):
            times = [measure(state, signum) for _ in range(args.repeat)]
            key = f"{state}/{signal.Signals(signum).name}"
            results[key] = {"median_s": round(statistics.median(times), 4),
                            "max_s": round(max(times), 4)}
            print(f"{key:24s} median {results[key]['median_s'] * 1000:7.1f} ms   "
                  f"max {results[key]['max_s'] * 1000:7.1f} ms", flush=True)
    worst = max(r["max_s"] for r in results.values())
    report = {"target_s": 0.5, "worst_s": worst, "cases": results}
    print(json.dumps(report, indent=2))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
