"""Xsens over CAN soak: 12 MTi nodes at 100 Hz through the SLCAN adapter, lost samples.

The Xsens simulator's nodes (``simulators/xsens_can.py``) on a 1 Mbit/s bus behind the
simulated SLCAN adapter on a pty serve from a child process (on a rig the adapter is
hardware: its thread must not share the reader's interpreter). The reader is the
daemon's: a ``Device`` running the Xsens driver over a ``CanLink`` in its reader thread,
through

- ``fast``: ``FastSlcanBus`` (``drivers/transports/slcan_fast.py``, what ``CanLink``
  uses for ``interface = "slcan"``), block reads after a ``select``;
- ``stock``: python-can's own ``slcanBus`` (one byte per read call, 1 ms port timeout),

for ``--seconds`` each (default 30), quiet and then beside ``--burners`` CPU-burning
processes (default 2; 0: quiet only), which the benchmark starts and stops.

Figures per run: per node the samples received and the samples lost, counted from the
MTi SampleTime steps (a step of k output periods is k - 1 lost samples: the measure a
host has), their total against the samples the simulator put on the bus in the window;
the adapter's dropped frames (its receive FIFO overflowed because the host did not read
in time: the loss the reader causes), the samples the simulator itself skipped (its
thread late: not the reader's loss), the decoder's fault counts; the CPU share of the
reader process and of the simulator process (CPU time over wall time, % of one core) and
the load average. JSON to ``benchmarks/results/latest/slcan_soak.json``, a table on
stdout (docs/performance.md, "Xsens over CAN", quotes it).

``python benchmarks/bench_slcan_soak.py [--seconds 30] [--burners 2] [--readers fast,stock]``
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import signal
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np
from _results import result_path

SENSORS = 12
RATE_HZ = 100.0
BITRATE = 1_000_000
#: seconds of streaming before the counted window opens
SETTLE_S = 1.0
#: the longest a device may take to stream
START_TIMEOUT_S = 20.0


# -- the simulator, in a child process ---------------------------------------------------


def _counters(sim: Any) -> dict[str, Any]:
    nodes = sim.nodes
    return {"due": [int(n.counter) for n in nodes], "skipped": [int(n.skipped) for n in nodes],
            "dropped": int(sim.adapter.frames_dropped),
            "delivered": int(sim.adapter.frames_delivered),
            "cpu_s": time.process_time(), "wall_s": time.monotonic()}


def _serve(conn: Any, sensors: int, rate_hz: float, nice: int) -> None:
    """Serve the simulated bus until told to stop; answer counter requests."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops us
    from mocapd.simulators.xsens_can import XsensCanSimulator

    # The adapter and the MTi nodes stand for hardware, which is never late and takes no
    # CPU from the host: a session of its own (the kernel's autogroup scheduling shares
    # CPU between sessions first, so the simulator does not eat the reader's share) and a
    # higher priority where the system allows it keep the simulator's own lateness
    # (samples its nodes skip) out of what the reader is measured on.
    os.setsid()
    applied = 0
    if nice:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, nice)
            applied = nice
            # between sessions the autogroup's niceness counts, not the process's
            with open("/proc/self/autogroup", "w") as f:
                f.write(str(nice))
        except OSError:
            pass
    sim = XsensCanSimulator(sensors=sensors, rate_hz=rate_hz, bitrate=BITRATE).start()
    try:
        conn.send((sim.path, applied))
        while True:
            command = conn.recv()
            conn.send(_counters(sim))
            if command == "stop":
                return
    except (EOFError, OSError):
        return
    finally:
        sim.stop()


class _Simulator:
    def __init__(self, sensors: int, rate_hz: float, nice: int) -> None:
        context = mp.get_context("spawn")
        self.conn, child = context.Pipe()
        self.process = context.Process(target=_serve, args=(child, sensors, rate_hz, nice),
                                       name="slcan-soak-simulator", daemon=True)
        self.process.start()
        if not self.conn.poll(60.0):
            self.close()
            raise RuntimeError("the simulator did not start within 60 s")
        self.path, self.nice = self.conn.recv()

    def counters(self) -> dict[str, Any]:
        self.conn.send("counters")
        return self.conn.recv()

    def close(self) -> dict[str, Any] | None:
        last = None
        if self.process.is_alive():
            try:
                self.conn.send("stop")
                if self.conn.poll(10.0):
                    last = self.conn.recv()
            except (EOFError, OSError):
                pass
            self.process.join(10.0)
            if self.process.is_alive():
                self.process.kill()
                self.process.join()
        return last


# -- CPU burners -------------------------------------------------------------------------


#: A burner spins until it is stopped, its parent is gone or its time is up (so that
#: none can outlive a killed benchmark).
_BURN = """
import os, sys, time
parent, end = int(sys.argv[1]), time.monotonic() + float(sys.argv[2])
while os.getppid() == parent and time.monotonic() < end:
    for _ in range(200000):
        pass
"""


class _Burners:
    """``count`` processes spinning on a core each, until :meth:`stop` (at most
    ``limit_s``). Each runs in its own session, as other programs on the machine do (the
    kernel's autogroup scheduling shares a core between sessions first)."""

    def __init__(self, count: int, limit_s: float, *, own_session: bool = True) -> None:
        self.processes = [subprocess.Popen([sys.executable, "-c", _BURN, str(os.getpid()),
                                            str(limit_s)], start_new_session=own_session)
                          for _ in range(count)]

    def stop(self) -> None:
        for proc in self.processes:
            if proc.poll() is None:
                proc.terminate()
        for proc in self.processes:
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self.processes = []


# -- the reader: the daemon's Device on the Xsens driver ---------------------------------


def _stock_slcan(**kwargs: Any) -> Any:
    """python-can's own slcan bus (CanLink swaps ``can.Bus`` itself for FastSlcanBus)."""
    import can

    return can.Bus(**kwargs)


class _Collector:
    """Each frame's per-node SampleTime (-1 where the node's sample is absent)."""

    def __init__(self) -> None:
        self.times: list[np.ndarray] = []
        self.arrivals: list[int] = []
        self.lock = threading.Lock()

    def __call__(self, frame: Any) -> None:
        times = frame.extras["sample_time_us"]
        with self.lock:
            self.times.append(np.array(times, dtype=np.int64))
            self.arrivals.append(time.monotonic_ns())

    def count(self) -> int:
        with self.lock:
            return len(self.times)

    def window(self, start: int, end: int) -> np.ndarray:
        with self.lock:
            return np.array(self.times[start:end]).reshape(-1, SENSORS)

    def gaps_ms(self, start: int, end: int) -> np.ndarray:
        """Wall-clock intervals between frames handed to the daemon, ms."""
        with self.lock:
            return np.diff(np.array(self.arrivals[start:end], dtype=np.int64)) / 1e6


def lost_by_sample_time(times: np.ndarray, period_us: float) -> tuple[np.ndarray, np.ndarray]:
    """Per node (columns of ``times``, -1 = absent): samples received and samples lost
    between its first and last received one (a SampleTime step of k periods: k - 1)."""
    received = np.zeros(times.shape[1], dtype=np.int64)
    lost = np.zeros(times.shape[1], dtype=np.int64)
    for node in range(times.shape[1]):
        column = times[:, node]
        column = column[column >= 0]
        received[node] = len(column)
        if len(column) < 2:
            continue
        steps = np.diff(column) % (1 << 32)
        periods = np.rint(steps / period_us).astype(np.int64)
        lost[node] = int(np.clip(periods - 1, 0, None).sum())
    return received, lost


def _schedstat(tid: int | None) -> tuple[int, int]:
    """(ns on a CPU, ns runnable but waiting for one) of thread ``tid`` (0, 0 unknown)."""
    try:
        with open(f"/proc/self/task/{tid}/schedstat") as f:
            run_ns, wait_ns, _ = f.read().split()
        return int(run_ns), int(wait_ns)
    except (OSError, ValueError, TypeError):
        return 0, 0


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def soak(reader: str, burners: int, seconds: float, sim_nice: int = 0,
         shared_session: bool = False) -> dict[str, Any]:
    """One run: ``reader`` (fast or stock) for ``seconds``, beside ``burners`` burners
    (in the reader's own session with ``shared_session``); the simulator at niceness
    ``sim_nice`` where allowed."""
    from mocapd.drivers.device import Device, DeviceState
    from mocapd.drivers.xsens.driver import XsensCanDriver

    sim = _Simulator(SENSORS, RATE_HZ, sim_nice)
    load: _Burners | None = None
    device = None
    try:
        link: dict[str, Any] = {"interface": "slcan", "channel": sim.path, "bitrate": BITRATE,
                                "sleep_after_open": 0}
        if reader == "stock":
            link["bus_factory"] = _stock_slcan
        driver = XsensCanDriver("xsens", {"sensors": SENSORS, "rate": RATE_HZ})
        collect = _Collector()
        load = _Burners(burners, START_TIMEOUT_S + SETTLE_S + seconds + 30.0,
                        own_session=not shared_session)
        device = Device(driver, link, collect, watchdog_s=5.0)
        device.start()
        deadline = time.monotonic() + START_TIMEOUT_S
        while device.state != DeviceState.STREAMING:
            if time.monotonic() > deadline:
                raise RuntimeError(f"{reader}: not streaming after {START_TIMEOUT_S:g} s "
                                   f"({device.stats().reason})")
            time.sleep(0.05)
        time.sleep(SETTLE_S)
        load_avg = os.getloadavg()
        faults_before = driver.faults.snapshot()
        tid = getattr(device._thread, "native_id", None)
        before, frames_before, cpu_before = sim.counters(), collect.count(), _cpu_s()
        sched_before = _schedstat(tid)
        wall_before = time.monotonic()
        time.sleep(seconds)
        after, frames_after, cpu_after = sim.counters(), collect.count(), _cpu_s()
        sched_after = _schedstat(tid)
        wall = time.monotonic() - wall_before
        faults = {k: v - faults_before.get(k, 0) for k, v in driver.faults.snapshot().items()
                  if v - faults_before.get(k, 0)}
    finally:
        if device is not None:
            device.stop()
        if load is not None:
            load.stop()
        sim.close()
    times = collect.window(frames_before, frames_after)
    gaps = collect.gaps_ms(frames_before, frames_after)
    received, lost = lost_by_sample_time(times, 1e6 / RATE_HZ)
    due = np.subtract(after["due"], before["due"])
    skipped = np.subtract(after["skipped"], before["skipped"])
    sent = due - skipped
    expected = received + lost
    # A sample the simulator skipped (its thread late) is a SampleTime gap too: the
    # reader's own losses are the gaps beyond those.
    reader_lost = np.clip(lost - skipped, 0, None)
    return {
        "reader": reader, "burners": burners, "seconds": round(wall, 2),
        "burners_session": "shared" if shared_session and burners else "own",
        "simulator_nice": sim.nice,
        "load_average_1_5_15_min": [round(x, 2) for x in load_avg],
        "frames": int(frames_after - frames_before),
        "samples_sent": int(sent.sum()), "samples_received": int(received.sum()),
        "samples_lost": int(lost.sum()),
        "loss_percent": round(100.0 * float(lost.sum()) / max(1, int(expected.sum())), 4),
        "lost_per_node": lost.tolist(),
        "lost_by_reader": int(reader_lost.sum()),
        "lost_by_reader_per_node": reader_lost.tolist(),
        "received_rate_hz_min": round(float(received.min()) / wall, 2),
        "frame_gap_ms_p99_max": [round(float(np.percentile(gaps, 99)), 1),
                                 round(float(gaps.max()), 1)] if len(gaps) else None,
        "adapter_dropped_frames": int(after["dropped"] - before["dropped"]),
        "simulator_skipped_samples": int(skipped.sum()),
        "decoder_faults": faults,
        "reader_cpu_percent": round(100.0 * (cpu_after - cpu_before) / wall, 1),
        # the reader thread's time runnable but without a CPU (the scheduler's delay)
        "reader_thread_waiting_percent": round(
            100.0 * (sched_after[1] - sched_before[1]) / 1e9 / wall, 1),
        "simulator_cpu_percent": round(100.0 * (after["cpu_s"] - before["cpu_s"])
                                       / (after["wall_s"] - before["wall_s"]), 1),
    }


def _row(r: dict[str, Any]) -> str:
    load = "quiet" if not r["burners"] else f"{r['burners']} burners" + (
        " (shared)" if r["burners_session"] == "shared" else "")
    return (f"{r['reader']:<6} {load:<10} load {r['load_average_1_5_15_min'][0]:>5.2f}  "
            f"received {r['samples_received']:>6} of {r['samples_sent']:>6} sent, lost "
            f"{r['samples_lost']:>5} ({r['loss_percent']:.3f} %: sim skipped "
            f"{r['simulator_skipped_samples']}, reader lost {r['lost_by_reader']}, worst node "
            f"{max(r['lost_by_reader_per_node'])}), adapter dropped "
            f"{r['adapter_dropped_frames']}; frame gaps p99/max {r['frame_gap_ms_p99_max']} ms"
            f"; CPU reader "
            f"{r['reader_cpu_percent']:.1f} % (waiting for a CPU "
            f"{r['reader_thread_waiting_percent']:.1f} %), simulator "
            f"{r['simulator_cpu_percent']:.1f} %")


def _interrupted(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0,
                        help="counted seconds per run (default 30)")
    parser.add_argument("--burners", type=int, default=2,
                        help="CPU-burning processes beside the loaded runs (default 2; 0: "
                             "quiet runs only)")
    parser.add_argument("--readers", default="fast,stock",
                        help="comma-separated: fast (FastSlcanBus), stock (python-can's "
                             "slcanBus); default both")
    parser.add_argument("--sim-nice", type=int, default=-10,
                        help="niceness of the simulator process where the system allows a "
                             "higher priority (default -10; 0: as the reader)")
    parser.add_argument("--shared-session", action="store_true",
                        help="start the burners in this process's session, so that they "
                             "share its autogroup's CPU (default: a session each, as other "
                             "programs on the machine)")
    args = parser.parse_args(argv)
    readers = [r.strip() for r in args.readers.split(",") if r.strip()]
    if not readers or any(r not in ("fast", "stock") for r in readers):
        parser.error("--readers takes fast, stock or both")
    if not args.seconds > 0 or args.burners < 0:
        parser.error("--seconds must be > 0 and --burners >= 0")
    # run_all.py stops a benchmark with SIGTERM: unwind, so the burners stop too
    signal.signal(signal.SIGTERM, _interrupted)
    loads = [0] + ([args.burners] if args.burners else [])
    runs = []
    for burners in loads:
        for reader in readers:
            result = soak(reader, burners, args.seconds, args.sim_nice,
                          args.shared_session)
            print(_row(result), flush=True)
            runs.append(result)
    out = {"sensors": SENSORS, "rate_hz": RATE_HZ, "bitrate": BITRATE,
           "seconds": args.seconds, "cpus": os.cpu_count(), "runs": runs}
    path = result_path("slcan_soak")
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
