"""Forward kinematics of the whole 128-DOF humanoid: one posture, and 100 batched.

Prints and writes ``benchmarks/results/latest/fk.json``: median and minimum microseconds, and
the load average (the machine may be shared). ``KinematicState.update`` builds the square
global transforms on first read: the ``..._and_joints`` and ``..._and_globals`` figures
add that read (the joint positions the daemon publishes, the globals an output reads).
``KinematicState.update`` runs its compiled kernel when JIT is on (``mocapd.jit``; off with
``MOCAPD_JIT=0``): the ``..._numpy_...`` figures are the numpy path, timed beside it.
``--cold``: also one update every 1/64 s, as the daemon runs it (caches cold), the
median thread CPU of a call over ``--cold-calls`` calls, numpy path and kernel in turn.
Run: ``.venv/bin/python benchmarks/bench_fk.py [--repeats N] [--cold]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import numpy as np
from _results import result_path

from mocapd import jit
from mocapd.animation.kinematics import KinematicState, forward_kinematics
from mocapd.models.humanoid import build_humanoid

RESULTS = result_path("fk")


def _timings_us(call, inner: int, repeats: int,
                clock=time.perf_counter_ns) -> tuple[float, float]:
    """(median, min) over ``repeats`` samples of the mean time of ``inner`` calls, in
    microseconds, on ``clock`` (wall by default; ``time.thread_time_ns``: CPU time of
    this thread). The minimum is the figure least disturbed by other processes."""
    call()  # warm caches (the FK plan is built on first use)
    samples = []
    for _ in range(repeats):
        start = clock()
        for _ in range(inner):
            call()
        samples.append((clock() - start) / inner / 1e3)
    return statistics.median(samples), min(samples)


def _numpy_state(skeleton) -> KinematicState:
    """A state on the numpy path whatever the switch says."""
    saved = os.environ.get(jit.ENV)
    os.environ[jit.ENV] = "0"
    try:
        return KinematicState(skeleton)
    finally:
        if saved is None:
            del os.environ[jit.ENV]
        else:
            os.environ[jit.ENV] = saved


def _cold_us(call, calls: int, period: float = 1 / 64) -> tuple[float, float]:
    """(median, 10th percentile) thread CPU in microseconds of ``call`` made once every
    ``period`` seconds (the daemon's rate: each call finds its caches cold)."""
    samples = []
    deadline = time.monotonic()
    for _ in range(calls):
        deadline += period
        time.sleep(max(0.0, deadline - time.monotonic()))
        start = time.thread_time_ns()
        call()
        samples.append((time.thread_time_ns() - start) / 1e3)
    samples.sort()
    return statistics.median(samples), samples[len(samples) // 10]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=31, help="timing samples (median)")
    parser.add_argument("--cold", action="store_true",
                        help="also time one update every 1/64 s (thread CPU, caches cold)")
    parser.add_argument("--cold-calls", type=int, default=320,
                        help="calls per cold timing (--cold)")
    args = parser.parse_args()
    human = build_humanoid()
    rng = np.random.default_rng(0)
    lo, hi = human.dof_limits.T
    dof = rng.uniform(lo, hi)
    gm = human.rest_gm.copy()
    batch_dof = rng.uniform(lo, hi, (100, human.n_dof))
    batch_gm = np.broadcast_to(gm, (100, 4, 4)).copy()
    state = KinematicState(human)
    numpy_state = _numpy_state(human)

    single, single_min = _timings_us(lambda: forward_kinematics(human, dof, gm), 200,
                                     args.repeats)
    update, update_min = _timings_us(lambda: state.update(dof, gm), 200, args.repeats)
    batch, batch_min = _timings_us(lambda: forward_kinematics(human, batch_dof, batch_gm), 5,
                                   args.repeats)
    cpu = time.thread_time_ns
    single_cpu, single_cpu_min = _timings_us(lambda: forward_kinematics(human, dof, gm), 200,
                                             args.repeats, cpu)
    update_cpu, update_cpu_min = _timings_us(lambda: state.update(dof, gm), 200,
                                             args.repeats, cpu)
    numpy_cpu, numpy_cpu_min = _timings_us(lambda: numpy_state.update(dof, gm), 200,
                                           args.repeats, cpu)
    batch_cpu, batch_cpu_min = _timings_us(
        lambda: forward_kinematics(human, batch_dof, batch_gm), 5, args.repeats, cpu)
    # The square (n_nodes, 4, 4) globals are built on first read: what a reader of every
    # frame pays (the daemon reads the joint positions, an output plugin the globals).
    joints_cpu, joints_cpu_min = _timings_us(
        lambda: (state.update(dof, gm), state.joint_positions()), 200, args.repeats, cpu)
    globals_cpu, globals_cpu_min = _timings_us(
        lambda: (state.update(dof, gm), state.global_), 200, args.repeats, cpu)
    cold = {}
    if args.cold:
        for _ in range(2):  # in turn, twice: the machine's load drifts
            for name, each in (("numpy", numpy_state), ("jit", state)):
                median, p10 = _cold_us(lambda each=each: each.update(dof, gm), args.cold_calls)
                cold.setdefault(f"cold_update_{name}_cpu_us", []).append(round(median, 1))
                cold.setdefault(f"cold_update_{name}_cpu_p10_us", []).append(round(p10, 1))
    result = {
        "benchmark": "forward kinematics, whole humanoid",
        "nodes": human.n_nodes,
        "dof": human.n_dof,
        "jit": state._kernel is not None,
        "single_posture_us": round(single, 2),
        "single_posture_min_us": round(single_min, 2),
        "kinematic_state_update_us": round(update, 2),
        "kinematic_state_update_min_us": round(update_min, 2),
        "batch_100_total_us": round(batch, 1),
        "batch_100_per_posture_us": round(batch / 100, 2),
        "batch_100_per_posture_min_us": round(batch_min / 100, 2),
        # CPU time of this thread (other processes' turns do not count)
        "single_posture_cpu_us": round(single_cpu, 2),
        "single_posture_cpu_min_us": round(single_cpu_min, 2),
        "kinematic_state_update_cpu_us": round(update_cpu, 2),
        "kinematic_state_update_cpu_min_us": round(update_cpu_min, 2),
        "kinematic_state_update_numpy_cpu_us": round(numpy_cpu, 2),
        "kinematic_state_update_numpy_cpu_min_us": round(numpy_cpu_min, 2),
        "kinematic_state_update_and_joints_cpu_us": round(joints_cpu, 2),
        "kinematic_state_update_and_joints_cpu_min_us": round(joints_cpu_min, 2),
        "kinematic_state_update_and_globals_cpu_us": round(globals_cpu, 2),
        "kinematic_state_update_and_globals_cpu_min_us": round(globals_cpu_min, 2),
        "batch_100_per_posture_cpu_us": round(batch_cpu / 100, 2),
        "batch_100_per_posture_cpu_min_us": round(batch_cpu_min / 100, 2),
        **cold,
        "repeats": args.repeats,
        "load_average_1min": round(os.getloadavg()[0], 2),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
