"""``mocapd`` with its compiled kernels timed: what ``bench_latency.py --kernel-times`` runs.

``python benchmarks/_kernel_times.py OUT.json ARGS...`` runs ``mocapd ARGS...`` in this
process with every kernel that :mod:`mocapd.jit` hands out to its callers wrapped in a
timer of the compiled call alone (``perf_counter_ns`` before and after it), and writes
each kernel's call durations in nanoseconds to ``OUT.json`` (``{"module.kernel": [ns,
...]}``) when the command returns. A helper built into another kernel's machine code is
left as numba's function (it is not a call of its own). The timer is one more Python call
around each kernel call, so the pipeline's own figures move a little with it: an option
of the benchmark, not its default.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

from mocapd import jit


def install() -> dict[str, list[int]]:
    """Time every kernel handed out from now on; the durations (ns) by kernel, filled in
    as they run."""
    times: dict[str, list[int]] = {}
    building = threading.local()
    compiled, build = jit.Kernel.compiled, jit.Kernel._build

    def building_build(self: jit.Kernel, numba: Any) -> Any:
        # the helpers this build asks for go into numba's scope: they stay numba's
        building.depth = getattr(building, "depth", 0) + 1
        try:
            return build(self, numba)
        finally:
            building.depth -= 1

    def timed_compiled(self: jit.Kernel) -> Any:
        kernel = compiled(self)
        if kernel is None or getattr(building, "depth", 0):
            return kernel
        calls = times.setdefault(f"{self.py_func.__module__}.{self.__name__}", [])
        clock, record = time.perf_counter_ns, calls.append

        def timed(*args: Any) -> Any:
            start = clock()
            try:
                return kernel(*args)
            finally:
                record(clock() - start)

        return timed

    jit.Kernel.compiled = timed_compiled  # type: ignore[method-assign]
    jit.Kernel._build = building_build  # type: ignore[method-assign]
    return times


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print("usage: _kernel_times.py OUT.json MOCAPD-ARGS...", file=sys.stderr)
        return 2
    out = Path(argv[0])
    times = install()
    from mocapd.cli.main import main as mocapd_main

    try:
        return mocapd_main(argv[1:])
    finally:
        out.write_text(json.dumps(times))


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
