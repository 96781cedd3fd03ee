"""What code costs after the machine idled: the cold frame (docs/performance.md).

A tracker's frames come every 1/64 s or so, and between two of them the daemon sleeps in
its poller. On a virtual machine the host runs other work on the core meanwhile, so a
frame's code runs with its instructions, branch history and address translations gone:
each distinct function it calls costs many times its figure in a loop. This measures that
on the machine it runs on, for the kinds of call the per-frame path is made of.

Each sample sleeps in ``select`` for an idle length (0 to 15.6 ms, one frame at 64 Hz),
then runs one item once and times it; the items take turns, so every item sees the same
sleeps. Figures: per item and idle length the median of the samples (us). The items:

- ``python call``: a call of an empty Python function (also what the timer itself costs);
- ``one numpy call``: ``ndarray.tolist`` of four floats;
- ``15 numpy calls``: nine kinds (reduce, reshape, concatenate, empty, vdot, tolist,
  tobytes, copy, copyto) on small arrays, the numpy glue a frame once made;
- ``kernel, 1 array`` / ``kernel, 35 arrays``: a compiled kernel (``mocapd.jit``) that
  returns one element, called with one and with 35 arrays (its dispatch and the
  arguments' unboxing; absent with ``MOCAPD_JIT=0``);
- ``Subscriber.recv``: a ``mocapd.protocol.Subscriber`` decoding one posture of the
  latency rig's shape (the client's own per-posture work, no socket).

Then what a frame's idle costs when the item ran once shortly before (a warm-up, as
``Subscriber(warm_up=True)`` does before a posture is due): each sample idles 15.6 ms in
all, the item running once 0.5 ms or 2 ms before its end; and, for comparison, the core
kept busy instead (a spin over the last 0.5 ms, the item not run before).

JSON to ``benchmarks/results/latest/cold.json``.

    python benchmarks/bench_cold.py [--samples 60]
"""

from __future__ import annotations

import argparse
import json
import os
import select
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from _results import result_path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import bench_protocol  # noqa: E402

from mocapd import jit  # noqa: E402
from mocapd.protocol import Subscriber  # noqa: E402

#: the idle lengths before a sample, ms (15.6: one frame at 64 Hz)
IDLE_MS = (0.0, 0.2, 1.0, 4.0, 15.6)
#: arguments of the many-argument kernel (the solver's kernel takes 35)
MANY = 35
#: what precedes a timed run in the warm-up figures: the ms before the end of the 15.6 ms
#: idle at which the item runs once (0: none), and whether that last stretch spins
WARM_UPS = {"run 0.5 ms before": (0.5, False), "run 2 ms before": (2.0, False),
            "spin the last 0.5 ms": (0.5, True)}


def _empty() -> None:
    return None


def _numpy_items() -> tuple[Callable[[], object], Callable[[], object]]:
    a, b, m = np.linspace(0.0, 1.0, 128), np.ones(4), np.ones((20, 3))
    out, mask = np.empty(128), np.zeros(12, bool)
    small = b.tolist

    def glue() -> None:
        np.add.reduce(a)
        a.reshape(-1, 4)
        m.reshape(60)
        np.concatenate((b, b))
        np.empty(8)
        np.empty(3)
        np.vdot(b, b)
        np.vdot(b, b)
        a.tolist()
        b.tolist()
        mask.tobytes()
        mask.tobytes()
        m.copy()
        np.copyto(out, a)
        np.maximum.reduce(a)

    return small, glue


def _one(a: np.ndarray) -> float:
    return a[0]


def _kernels() -> dict[str, Callable[[], object]]:
    """The compiled kernels' items (none when the kernels are off)."""
    one = jit.Kernel(_one).compiled()
    names = [f"a{i}" for i in range(MANY)]
    namespace: dict[str, object] = {}
    exec(f"def _many({', '.join(names)}):\n    return a0[0] + a{MANY - 1}[0]\n", namespace)
    many = jit.Kernel(namespace["_many"]).compiled()  # type: ignore[arg-type]
    if one is None or many is None:
        return {}
    arrays = [np.zeros(8 + i) for i in range(MANY)]
    first = arrays[0]
    one(first)
    many(*arrays)
    return {"kernel, 1 array": lambda: one(first),
            f"kernel, {MANY} arrays": lambda: many(*arrays)}


def _subscriber(calls: int) -> Callable[[], object]:
    frames = bench_protocol._daemon_frames(256, False)
    # (no warm-up of its own: the warm-up figures run it themselves)
    sub = Subscriber("tcp://127.0.0.1:1", agents=["alice"], topics=["posture"],
                     keep_all=True, warm_up=False)
    sub._single = bench_protocol._Frames(frames * (calls // len(frames) + 2))
    sub.recv(1.0)
    return lambda: sub.recv(1.0)


def measure(samples: int) -> dict:
    small, glue = _numpy_items()
    items: dict[str, Callable[[], object]] = {
        "python call": _empty, "one numpy call": small, "15 numpy calls": glue,
        **_kernels(),
        "Subscriber.recv": _subscriber(samples * (len(IDLE_MS) + 2 * len(WARM_UPS)))}
    wake_r, wake_w = os.pipe()
    clock = time.perf_counter_ns
    figures: dict[str, dict[str, float]] = {name: {} for name in items}
    load_before = os.getloadavg()
    try:
        for idle_ms in IDLE_MS:
            taken: dict[str, list[float]] = {name: [] for name in items}
            for i in range(samples * len(items)):
                name = list(items)[i % len(items)]
                fn = items[name]
                if idle_ms:
                    select.select([wake_r], [], [], idle_ms / 1e3)
                t0 = clock()
                fn()
                taken[name].append((clock() - t0) / 1e3)
            print(f"idle {idle_ms:5} ms: " + ", ".join(
                f"{n} {statistics.median(v):.1f}" for n, v in taken.items()), flush=True)
            for name, values in taken.items():
                figures[name][f"idle {idle_ms:g} ms"] = round(statistics.median(values), 1)
        warmed = _warm_ups(items, samples, wake_r, clock)
    finally:
        os.close(wake_r)
        os.close(wake_w)
    return {"benchmark": "cold", "samples_per_figure": samples,
            "jit": bool(_kernels()),
            "idle_ms": list(IDLE_MS),
            "median_us": figures,
            "after_a_warm_up_median_us": warmed,
            "load_average_1_5_15_min": [round(x, 2) for x in load_before]}


def _warm_ups(items: dict[str, Callable[[], object]], samples: int, wake: int,
              clock: Callable[[], int]) -> dict[str, dict[str, float]]:
    """Per item and :data:`WARM_UPS` entry, the median run (us) after a 15.6 ms idle
    whose end is that entry's."""
    idle_s = IDLE_MS[-1] / 1e3
    taken = {name: {way: [] for way in WARM_UPS} for name in items}
    for i in range(samples * len(items) * len(WARM_UPS)):
        name = list(items)[i % len(items)]
        way = list(WARM_UPS)[(i // len(items)) % len(WARM_UPS)]
        before_ms, spin = WARM_UPS[way]
        fn = items[name]
        select.select([wake], [], [], idle_s - before_ms / 1e3)
        if spin:
            end = clock() + int(before_ms * 1e6)
            while clock() < end:
                pass
        else:
            fn()
            select.select([wake], [], [], before_ms / 1e3)
        t0 = clock()
        fn()
        taken[name][way].append((clock() - t0) / 1e3)
    figures = {name: {way: round(statistics.median(v), 1) for way, v in row.items()}
               for name, row in taken.items()}
    print("after a 15.6 ms idle: " + "; ".join(
        f"{name} " + ", ".join(f"{way} {v}" for way, v in row.items())
        for name, row in figures.items()), flush=True)
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(prog="bench_cold.py", description=__doc__.split("\n")[0])
    parser.add_argument("--samples", type=int, default=60,
                        help="samples per item and idle length (default 60)")
    parser.add_argument("--out", type=Path, default=result_path("cold"))
    args = parser.parse_args()
    if args.samples < 1:
        parser.error("--samples must be at least 1")
    result = measure(args.samples)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    width = max(len(n) for n in result["median_us"])
    print(f"\n{'median us after an idle of (ms)':{width}} "
          + "".join(f"{i:>8g}" for i in IDLE_MS))
    for name, row in result["median_us"].items():
        print(f"{name:{width}} " + "".join(f"{row[f'idle {i:g} ms']:>8}" for i in IDLE_MS))
    print(f"\n{'median us after 15.6 ms, ending:':{width}} "
          + "".join(f"{way:>22}" for way in WARM_UPS))
    for name, row in result["after_a_warm_up_median_us"].items():
        print(f"{name:{width}} " + "".join(f"{row[way]:>22}" for way in WARM_UPS))
    print(f"figures: {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
