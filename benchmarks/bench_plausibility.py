"""CPU cost of the plausibility stage per frame (docs/plausibility.md#cost).

Every driver's frames pass ``PlausibilityFilter.apply``. This measures its thread CPU
per frame on made streams of each frame shape the families give: 12 sensors with
position (Flock, LIBERTY), 4 (FASTRAK), 2 (Hydra), 12 orientation only (Xsens MTi bus),
and 12 sensors with one of them lost in every frame (the stage's general path). A
sensor moves 1 mm and turns 0.2 degrees a frame at 64 Hz (nothing is rejected).

The implementations run, alternating in rounds, on the same frames: **before** the
frozen copy in ``tests/drivers/reference_plausibility.py``, **after** the current
``mocapd.drivers.plausibility`` (its usual frame one compiled kernel call when JIT is on,
``mocapd.jit``), **after_numpy** the current one on its numpy path (as with
``MOCAPD_JIT=0``), and the current one with its single-word sign-flip test off
(``flip_check=False``: what the test costs). Figures: per case and implementation the
median and best of the rounds' thread CPU per frame (us), and the 1-minute load average
at the start and end (a loaded machine inflates both alike). JSON to
``benchmarks/results/latest/plausibility.json``.

``--cold``: also one frame every 1/64 s, as a driver's thread runs the stage (caches
cold between frames): per case, kernel and numpy path in turn each round, the median
(and 10th percentile) thread CPU of a frame over ``--cold-frames`` frames; the best of
the rounds' medians is the figure least disturbed by other processes.

    python benchmarks/bench_plausibility.py [--frames 2000] [--rounds 7] [--cold]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from _results import result_path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests" / "drivers"))

import reference_plausibility as before  # noqa: E402

from mocapd import jit  # noqa: E402
from mocapd.drivers import plausibility as after  # noqa: E402
from mocapd.drivers.frame import SensorFrame  # noqa: E402
from mocapd.faults import FaultCounter  # noqa: E402

PERIOD_NS = 15_625_000  # 64 Hz
#: case: (sensors, has_position, sensors lost in every frame)
CASES: dict[str, tuple[int, bool, tuple[int, ...]]] = {
    "12 sensors (flock, liberty)": (12, True, ()),
    "4 sensors (fastrak)": (4, True, ()),
    "2 sensors (hydra)": (2, True, ()),
    "12 orientation only (xsens)": (12, False, ()),
    "12 sensors, one lost": (12, True, (5,)),
}


def stream(sensors: int, has_position: bool, lost: tuple[int, ...], frames: int,
           seed: int = 0) -> list[SensorFrame]:
    """``frames`` plausible frames of ``sensors`` sensors moving slowly."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-0.5, 0.5, (sensors, 3))
    axis = rng.normal(size=(sensors, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    out = []
    for k in range(frames):
        pos = pos + rng.normal(scale=0.001, size=(sensors, 3))
        half = np.radians(0.1) * k
        quat = np.concatenate([np.full((sensors, 1), np.cos(half)), axis * np.sin(half)], 1)
        valid = np.ones(sensors, bool)
        valid[list(lost)] = False
        out.append(SensorFrame("d", k, pos.copy() if has_position
                               else np.full((sensors, 3), np.nan), quat, valid,
                               k * PERIOD_NS, has_position=has_position))
    return out


def make_stage(module: Any, numpy_path: bool = False, **limits: Any) -> Any:
    """A fresh stage of ``module``; ``numpy_path``: built as with ``MOCAPD_JIT=0``."""
    saved = os.environ.get(jit.ENV)
    if numpy_path:
        os.environ[jit.ENV] = "0"
    try:
        return module.PlausibilityFilter(module.PlausibilityLimits(**limits),
                                         FaultCounter("d"), "d")
    finally:
        if saved is None:
            os.environ.pop(jit.ENV, None)
        else:
            os.environ[jit.ENV] = saved


def _fresh_flags(frames: list[SensorFrame]) -> None:
    for f in frames:  # a fresh copy of the flags: a rejection would change them
        f.valid = f.valid.copy()


def _no_rejections(stage: Any, module: Any) -> None:
    if stage.rejected:
        raise RuntimeError(f"{module.__name__}: rejected {stage.rejected} plausible readings")


def cpu_per_frame_us(module: Any, frames: list[SensorFrame], numpy_path: bool = False,
                     **limits: Any) -> float:
    """Thread CPU per frame of a fresh stage over ``frames``, us."""
    stage = make_stage(module, numpy_path, **limits)
    _fresh_flags(frames)
    start = time.thread_time_ns()
    for f in frames:
        stage.apply((f,))
    used = time.thread_time_ns() - start
    _no_rejections(stage, module)
    return used / len(frames) / 1e3


def cold_cpu_us(frames: list[SensorFrame], numpy_path: bool, count: int,
                period: float = PERIOD_NS / 1e9) -> tuple[float, float]:
    """(median, 10th percentile) thread CPU of one frame, us, of a fresh current stage
    given one of ``frames`` every ``period`` s (the first 40 frames, warm-up, not
    counted; ``count`` counted)."""
    stage = make_stage(after, numpy_path)
    frames = frames[:count + 40]
    _fresh_flags(frames)
    samples = []
    deadline = time.monotonic()
    for k, f in enumerate(frames):
        deadline += period
        time.sleep(max(0.0, deadline - time.monotonic()))
        start = time.thread_time_ns()
        stage.apply((f,))
        used = time.thread_time_ns() - start
        if k >= 40:
            samples.append(used / 1e3)
    _no_rejections(stage, after)
    samples.sort()
    return statistics.median(samples), samples[len(samples) // 10]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--cold", action="store_true",
                        help="also one frame every 1/64 s (thread CPU, caches cold)")
    parser.add_argument("--cold-frames", type=int, default=192,
                        help="frames per cold timing (--cold)")
    args = parser.parse_args(argv)
    jit_on = make_stage(after)._kernel is not None
    print(f"JIT {'on' if jit_on else 'off'} (the after figures)")
    load_start = os.getloadavg()[0]
    results: dict[str, Any] = {}
    for name, (sensors, has_position, lost) in CASES.items():
        frames = stream(sensors, has_position, lost, args.frames)
        times: dict[str, list[float]] = {"before": [], "after": [], "after_numpy": [],
                                         "no_flip_test": []}
        for _ in range(args.rounds):
            times["before"].append(cpu_per_frame_us(before, frames))
            times["after"].append(cpu_per_frame_us(after, frames))
            times["after_numpy"].append(cpu_per_frame_us(after, frames, numpy_path=True))
            times["no_flip_test"].append(cpu_per_frame_us(after, frames, flip_check=False))
        row = {impl: {"median_us": round(statistics.median(t), 2),
                      "best_us": round(min(t), 2)} for impl, t in times.items()}
        row["speedup_median"] = round(row["before"]["median_us"]
                                      / row["after"]["median_us"], 2)
        results[name] = row
        print(f"{name:30s} before {row['before']['median_us']:6.1f} us "
              f"(best {row['before']['best_us']:5.1f})  after "
              f"{row['after']['median_us']:6.1f} us (best {row['after']['best_us']:5.1f})"
              f"  x{row['speedup_median']}  numpy path "
              f"{row['after_numpy']['median_us']:5.1f} (best "
              f"{row['after_numpy']['best_us']:5.1f})  (no flip test "
              f"{row['no_flip_test']['median_us']:5.1f})")
    if args.cold:
        for name, (sensors, has_position, lost) in CASES.items():
            frames = stream(sensors, has_position, lost, args.cold_frames + 40)
            cold: dict[str, list[tuple[float, float]]] = {"after": [], "after_numpy": []}
            for _ in range(args.rounds):
                cold["after"].append(cold_cpu_us(frames, False, args.cold_frames))
                cold["after_numpy"].append(cold_cpu_us(frames, True, args.cold_frames))
            row = results[name]
            for impl, got in cold.items():
                medians = [m for m, _ in got]
                row[impl]["cold_median_us"] = round(statistics.median(medians), 2)
                row[impl]["cold_best_median_us"] = round(min(medians), 2)
                row[impl]["cold_best_p10_us"] = round(min(p for _, p in got), 2)
            print(f"{name:30s} cold: after {row['after']['cold_median_us']:6.1f} us "
                  f"(best {row['after']['cold_best_median_us']:5.1f})  numpy path "
                  f"{row['after_numpy']['cold_median_us']:6.1f} us (best "
                  f"{row['after_numpy']['cold_best_median_us']:5.1f})")
    load_end = os.getloadavg()[0]
    print(f"load average (1 min): {load_start:.2f} at start, {load_end:.2f} at end")
    out = {"frames": args.frames, "rounds": args.rounds, "period_ns": PERIOD_NS,
           "jit": jit_on, "cold_frames": args.cold_frames if args.cold else None,
           "load_1min": [round(load_start, 2), round(load_end, 2)],
           "cases": results}
    path = result_path("plausibility")
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
