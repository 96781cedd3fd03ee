"""``bench_latency.py --kernel-times``: the daemon's kernels timed by ``_kernel_times.py``,
and the figures the benchmark makes of those times.

A kernel that calls a helper kernel must still build with the timers installed (the
helper goes into numba's scope as numba's function, not as a timer), on a cold cache as on
a fresh machine: the kernels are written into a package under ``tmp_path``, so that their
cache files are the test's alone.
"""

from __future__ import annotations

import importlib.util
import json
import sys
import textwrap
from pathlib import Path

import pytest
from support import REPO
from support.kernel_package import write_kernel_package
from support.python_process import run_python

sys.path.insert(0, str(REPO / "benchmarks"))
import bench_latency

needs_numba = pytest.mark.skipif(importlib.util.find_spec("numba") is None,
                                 reason="numba is not installed")

#: installs the timers, builds the caller (cold cache), calls it three times; prints the
#: results, then the kernels timed and how many calls each
PROBE = """\
import json, sys
sys.path.insert(0, {benchmarks!r})
sys.path.insert(0, {root!r})
import _kernel_times
times = _kernel_times.install()
from kernels_under_test.caller import twice_scaled
kernel = twice_scaled.compiled()
print(json.dumps([[kernel(1.5) for _ in range(3)],
                  {{name: len(calls) for name, calls in times.items()}},
                  all(ns > 0 for calls in times.values() for ns in calls)]))
"""


@needs_numba
def test_a_kernel_with_a_helper_builds_cold_and_only_its_own_calls_are_timed(
        tmp_path: Path) -> None:
    write_kernel_package(tmp_path, factor=3)
    code = textwrap.dedent(PROBE.format(benchmarks=str(REPO / "benchmarks"),
                                        root=str(tmp_path)))
    results, counts, positive = json.loads(run_python(code, PYTHONDONTWRITEBYTECODE="1"))
    assert results == [9.0, 9.0, 9.0]
    assert counts == {"kernels_under_test.caller.twice_scaled": 3}
    assert positive


def test_the_figures_sum_the_kernels_of_every_frame_and_take_them_off_the_daemon() -> None:
    postures = 100
    times = {
        "a.every": [10_000] * 50 + [30_000] * 50,         # median 20 us, once a posture
        "b.twice": [5_000] * 200,                         # 5 us, twice a posture
        "c.rare": [900_000] * 10,                         # 0.1 a posture: not a frame's
        "d.never": [],
    }
    figures = bench_latency._kernel_figures(times, postures, end_to_end_us=1000.0,
                                            daemon_us=400.0, floor_us=500.0)
    assert set(figures["kernels"]) == {"a.every", "b.twice", "c.rare"}
    assert figures["kernels"]["b.twice"]["calls_per_posture"] == 2.0
    assert figures["kernels"]["a.every"]["p50_us"] == 20.0
    assert figures["kernels"]["c.rare"]["p90_us"] == 900.0
    assert figures["every_frame_sum_of_medians_us"] == 25.0
    assert figures["daemon_python_between_us"] == 375.0
    assert figures["end_to_end_without_it_us"] == 625.0
    assert figures["its_ratio_to_floor"] == 1.25
