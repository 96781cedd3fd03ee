"""Live-mocap conversion cost per frame: 12 sensors -> 128-DOF humanoid DOF and GM.

Measures, on the default-12 placement:
- ``solve``: the orientation solver alone (segment rotations -> joint DOF);
- ``action_frame``: a full ``LiveMocapAction`` frame (``action.execute``: newest
  readings, tracker-to-world, calibration offsets, solve, location, lost-sensor
  bookkeeping, stamps), without the agent's blending and FK, every sensor valid;
- ``action_frame_one_lost``: the same with one sensor (the left forearm) lost;
- ``action_frame_smoothing``: the same with the One Euro filter on;
- each action frame's ``fast_path``: the share of frames whose solve took the solver's
  usual-frame path (no gimbal lock near, the first branch within the limits), and
  ``clamp_path``: the share that took the clamped first branch (a joint just past a
  limit, the other branch certainly worse: no branch choice);
- ``action_frame_cold``: ``action_frame`` at the daemon's pace, one frame every 1/64 s
  with the thread asleep between (caches and branch predictors cold, as in the daemon,
  where the device's frames come apart: the NUMBER of calls a frame is what counts);
- ``action_frame_less_solve`` and ``action_frame_cold_less_solve``: the CPU time of the
  same frames less that of their solve (the solver's call timed inside the frame: the
  action's own per-frame work), and ``feed`` / ``feed_cold``: the CPU time of the
  frame's ``action.feed`` (with JIT on the action takes the frame's readings into its
  history in its frame's compiled call: that work counts in ``action_frame`` then).

Median and p99 in microseconds over many frames of a moving performer (wall time), and
the median and best CPU time of this thread (``time.thread_time``: what other processes'
turns on a shared machine do not inflate), with the load average before and after.
Writes ``benchmarks/results/latest/mocap.json``. ``--baseline``
stores the run as the file's ``baseline`` entry (run it on an older commit to keep the
figures to compare with); a normal run keeps the stored baseline (that of the last run,
else the committed reference's).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
from _results import reference_path, result_path

from mocapd.animation.agent import Agent
from mocapd.drivers.frame import SensorFrame
from mocapd.evaluation.segment_poses import segment_poses
from mocapd.mocap.placement import load_profile
from mocapd.models.humanoid import build_humanoid
from mocapd.rotations import quat_to_matrix

FRAMES = 3000
REPEAT = 5
#: frames of the cold run, and its frame period (the Flock's group-mode rate)
COLD_FRAMES = 300
COLD_PERIOD_S = 1.0 / 64.0
LOST_SEGMENT = "l_forearm"
OUT = result_path("mocap")


def _motion(skeleton, n):
    t = np.arange(n) / 100.0
    dof = np.tile(skeleton.rest_dof, (n, 1))
    for name in ("l_shoulder", "r_shoulder", "l_elbow", "r_elbow", "l_hip", "r_hip",
                 "l_knee", "r_knee", "lumbar_lower", "neck_lower"):
        d = skeleton.joint(name).dofs
        lim = skeleton.dof_limits[d]
        dof[:, d] = lim.mean(1) + 0.3 * (lim[:, 1] - lim[:, 0]) / 2 * np.sin(t)[:, None]
    gm = np.tile(skeleton.rest_gm, (n, 1, 1))
    return t, dof, gm


def _percentiles(samples: list[float], cpu: list[float] | None = None) -> dict[str, float]:
    s = sorted(samples)
    out = {"median_us": round(statistics.median(s), 2),
           "p99_us": round(s[int(0.99 * (len(s) - 1))], 2)}
    if cpu:
        out |= {"cpu_median_us": round(statistics.median(cpu), 2),
                "cpu_best_us": round(min(cpu), 2)}
    return out


def _calibrated_action(skeleton, segments, **params: Any):
    agent = Agent("bench", skeleton)
    action = agent.create_action("live-mocap", "live", **params)
    cal = action.calibrate(window_s=0.05)
    rest_pos, rest_quat = segment_poses(skeleton, skeleton.rest_dof[None],
                                        skeleton.rest_gm[None], segments)
    valid = np.ones(len(segments), dtype=bool)
    k = 0
    while cal.result is None:
        action.feed(SensorFrame("tracker", k, rest_pos[0], rest_quat[0], valid, int(k * 1e7)))
        k += 1
    agent.start("live", duration=0.0)
    agent.update(0.0)
    return action


def _solve_path(solver) -> tuple[bool, bool]:
    """Whether the solver's last solve took its usual-frame path (no lock near, the
    first branch fits: its angles are then one of its output buffers' views), and
    whether it took the clamped first branch (its own all-False ``_previous_alt``)."""
    clamped = solver._previous_alt is getattr(solver, "_cf_alt", None)
    return not clamped and any(solver._previous is v for v in solver._chosen_views), clamped


class _TimedSolve:
    """The thread CPU time (ns) spent in ``solver.solve`` since the last ``take``: the
    instance's solve wrapped (``remove`` puts the class's back)."""

    def __init__(self, solver: Any) -> None:
        self.solver = solver
        self.spent = 0
        solve = solver.solve

        def timed(*args: Any, **kwargs: Any) -> Any:
            c = time.thread_time_ns()
            try:
                return solve(*args, **kwargs)
            finally:
                self.spent += time.thread_time_ns() - c

        solver.solve = timed

    def take(self) -> int:
        spent, self.spent = self.spent, 0
        return spent

    def remove(self) -> None:
        del self.solver.solve


def _action_frames(action, pos, quat, valid
                   ) -> tuple[list[float], list[float], float, float, list[float],
                              list[float]]:
    """Wall and CPU microseconds of ``action.execute`` per frame (the feed is not
    counted), the shares of frames whose solve took the usual-frame path and the
    clamped first branch, and per frame the CPU microseconds less the solve's and of
    the feed."""
    # The motion plays REPEAT times on one clock: every frame's time is newer than the
    # last (a frame not newer than a sensor's last reading would only replace it).
    n = len(pos)
    frames = [SensorFrame("tracker", k, pos[k % n], quat[k % n], valid, int(1e9 + k * 1e7))
              for k in range(REPEAT * n)]
    out, cpu, less, feed = [], [], [], []
    fast = clamp = 0
    timed = _TimedSolve(action.solver)
    for k, frame in enumerate(frames):
        c = time.thread_time_ns()
        action.feed(frame)
        feed.append((time.thread_time_ns() - c) / 1000)
        timed.take()
        c = time.thread_time_ns()
        a = time.perf_counter_ns()
        action.execute(1.0 + k * 0.01)
        out.append((time.perf_counter_ns() - a) / 1000)
        cpu.append((time.thread_time_ns() - c) / 1000)
        less.append(cpu[-1] - timed.take() / 1000)
        usual, clamped = _solve_path(action.solver)
        fast += usual
        clamp += clamped
    timed.remove()
    return out, cpu, fast / len(frames), clamp / len(frames), less, feed


def _cold_frames(action, pos, quat, valid
                 ) -> tuple[list[float], list[float], list[float], list[float]]:
    """Wall and CPU microseconds of ``action.execute`` per frame, one frame every
    COLD_PERIOD_S with the thread asleep in between (the feed is not counted), and
    per frame the CPU microseconds less the solve's and of the feed."""
    n = len(pos)
    out, cpu, less, feed = [], [], [], []
    timed = _TimedSolve(action.solver)
    for k in range(COLD_FRAMES):
        frame = SensorFrame("tracker", k, pos[k % n], quat[k % n], valid,
                            int(1e12 + k * 1e7))
        time.sleep(COLD_PERIOD_S)
        c = time.thread_time_ns()
        action.feed(frame)
        feed.append((time.thread_time_ns() - c) / 1000)
        timed.take()
        c = time.thread_time_ns()
        a = time.perf_counter_ns()
        action.execute(1e3 + k * 0.01)
        out.append((time.perf_counter_ns() - a) / 1000)
        cpu.append((time.thread_time_ns() - c) / 1000)
        less.append(cpu[-1] - timed.take() / 1000)
    timed.remove()
    return out, cpu, less, feed


def _cpu(samples: list[float]) -> dict[str, float]:
    return {"cpu_median_us": round(statistics.median(samples), 2),
            "cpu_best_us": round(min(samples), 2)}


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True, cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def measure() -> dict[str, Any]:
    """Every figure of this benchmark, measured now."""
    load_before = os.getloadavg()
    skeleton = build_humanoid()
    segments = load_profile("default-12").segments
    _, dof, gm = _motion(skeleton, FRAMES)
    pos, quat = segment_poses(skeleton, dof, gm, segments)
    rot = quat_to_matrix(quat)
    all_valid = np.ones(len(segments), dtype=bool)
    one_lost = all_valid.copy()
    one_lost[segments.index(LOST_SEGMENT)] = False

    action = _calibrated_action(skeleton, segments)
    solve, solve_cpu = [], []
    for _ in range(REPEAT):
        for i in range(FRAMES):
            c = time.thread_time_ns()
            a = time.perf_counter_ns()
            action.solver.solve(rot[i])
            solve.append((time.perf_counter_ns() - a) / 1000)
            solve_cpu.append((time.thread_time_ns() - c) / 1000)
    whole = _action_frames(action, pos, quat, all_valid)
    lost = _action_frames(_calibrated_action(skeleton, segments), pos, quat, one_lost)
    smooth = _action_frames(_calibrated_action(skeleton, segments, smoothing=True),
                            pos, quat, all_valid)
    cold = _cold_frames(action, pos, quat, all_valid)
    def frame_figures(figures: tuple[list[float], list[float], float, float, list[float],
                                     list[float]]) -> dict[str, float]:
        return _percentiles(figures[0], figures[1]) | {"fast_path": round(figures[2], 3),
                                                       "clamp_path": round(figures[3], 3)}

    return {
        "commit": _commit(),
        "sensors": len(segments),
        "frames": FRAMES * REPEAT,
        "solve": _percentiles(solve, solve_cpu),
        "action_frame": frame_figures(whole),
        "action_frame_one_lost": frame_figures(lost) | {"lost": LOST_SEGMENT},
        "action_frame_smoothing": frame_figures(smooth),
        "action_frame_cold": _percentiles(*cold[:2]) | {"period_s": round(COLD_PERIOD_S, 4)},
        "action_frame_less_solve": _cpu(whole[4]),
        "action_frame_cold_less_solve": _cpu(cold[2]),
        "feed": _cpu(whole[5]),
        "feed_cold": _cpu(cold[3]),
        "load_average_1min": {"before": round(load_before[0], 2),
                              "after": round(os.getloadavg()[0], 2)},
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", action="store_true",
                        help="store this run as the baseline to compare with")
    args = parser.parse_args(argv)
    stored = {}
    for path in (OUT, reference_path("mocap")):
        try:
            stored = json.loads(path.read_text())
            break
        except (OSError, json.JSONDecodeError):
            continue
    run = measure()
    if args.baseline:
        result = dict(stored) | {"baseline": run}
    else:
        result = run | {"aim_us": 50}
        if "baseline" in stored:
            result["baseline"] = stored["baseline"]
    OUT.parent.mkdir(exist_ok=True)
    OUT.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
