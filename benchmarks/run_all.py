"""Runs every ``benchmarks/bench_*.py`` in turn (``make bench``).

Each benchmark script measures one thing, prints its figures and writes them as JSON to
the run's results folder, ``benchmarks/results/latest/`` (untracked; ``_results.py``).
This runner shows which benchmark runs (``[i/n] name``, then its exit and elapsed time),
draws each JSON as a figure beside it when matplotlib is installed (``<name>.png``, with
the reference figures for comparison) and gathers them into ``summary.json`` with the
machine it ran on. The committed reference figures in ``benchmarks/results/*.json`` change
only with ``--update-reference``. Ctrl-C stops the running benchmark and the run: one
line, exit 130, the figures of the benchmarks that finished are kept. Benchmarks report;
they do not pass or fail on a time.

    python benchmarks/run_all.py [NAME ...] [--update-reference] [--no-plots]
                                 [--results DIR] [--reference DIR] [--benchmarks DIR]
"""

from __future__ import annotations

import argparse
import difflib
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from _results import ENV, LATEST, REFERENCE

HERE = Path(__file__).resolve().parent
#: exit code of a run stopped by Ctrl-C (128 + SIGINT)
EXIT_INTERRUPTED = 130
#: seconds a stopped benchmark gets to end before it is killed
STOP_GRACE_S = 5.0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="run_all.py", description="Run the benchmarks (make bench).")
    parser.add_argument("names", nargs="*", metavar="NAME",
                        help="only these benchmarks (bench_NAME.py; default: all)")
    parser.add_argument("--update-reference", action="store_true",
                        help="after the run, copy its figures (JSON and plots) over the "
                             "committed reference ones in benchmarks/results/")
    parser.add_argument("--no-plots", action="store_true", help="JSON only, no figures")
    parser.add_argument("--results", type=Path, default=LATEST, metavar="DIR",
                        help="folder for this run's figures (default "
                             "benchmarks/results/latest, untracked)")
    parser.add_argument("--reference", type=Path, default=REFERENCE, metavar="DIR",
                        help="folder of the reference figures (default benchmarks/results)")
    parser.add_argument("--benchmarks", type=Path, default=HERE, metavar="DIR",
                        help="folder holding the bench_*.py scripts (default: this one)")
    return parser


def _machine() -> dict[str, Any]:
    return {"python": platform.python_version(), "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(), "cpus": os.cpu_count()}


def _summary(results: Path) -> Path:
    """``summary.json`` of every benchmark JSON in ``results``, with the machine."""
    summary: dict[str, Any] = {"machine": _machine(),
                               "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                               "results": {}}
    for path in sorted(results.glob("*.json")):
        if path.name == "summary.json":
            continue
        try:
            summary["results"][path.stem] = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            summary["results"][path.stem] = {"error": f"unreadable: {exc}"}
    out = results / "summary.json"
    out.write_text(json.dumps(summary, indent=2) + "\n")
    return out


def _plotter(enabled: bool) -> Any:
    """The figure function, or None (with one line saying why) without matplotlib."""
    if not enabled:
        return None
    try:
        from mocapd.plots.bench import benchmark_figure
        from mocapd.plots.canvas import PlotUnavailable, require

        require()
    except ImportError:
        print("plots: mocapd is not importable; JSON only", flush=True)
        return None
    except PlotUnavailable as exc:
        print(f"plots: {exc}; JSON only", flush=True)
        return None
    return benchmark_figure


def _plot(plotter: Any, json_path: Path, reference: Path) -> Path | None:
    try:
        result = json.loads(json_path.read_text())
        ref = json.loads(reference.read_text()) if reference.is_file() else None
    except (OSError, json.JSONDecodeError) as exc:
        print(f"    plot {json_path.stem}: skipped ({exc})", flush=True)
        return None
    return plotter(json_path.with_suffix(".png"), json_path.stem, result, ref)


def _stop(proc: subprocess.Popen) -> None:
    """End a benchmark and whatever it started (its own process group), politely first."""
    for sig, wait in ((signal.SIGTERM, STOP_GRACE_S), (signal.SIGKILL, None)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue


def _update_reference(results: Path, reference: Path, names: list[str]) -> None:
    copied = []
    for name in names:
        for suffix in (".json", ".png"):
            src = results / f"{name}{suffix}"
            if src.is_file():
                shutil.copyfile(src, reference / src.name)
                copied.append(src.name)
    if copied:
        _summary(reference)
    print(f"reference updated in {reference}: {', '.join(copied) or 'nothing'}", flush=True)


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    results: Path = args.results.resolve()
    reference: Path = args.reference.resolve()
    if results == reference:
        print("run_all.py: error: --results is the reference folder; use --update-reference "
              "to replace the reference figures", file=sys.stderr)
        return 2
    results.mkdir(parents=True, exist_ok=True)
    scripts = sorted(args.benchmarks.glob("bench_*.py"))
    known = [s.stem.removeprefix("bench_") for s in scripts]
    unknown = [n for n in args.names if n not in known]
    if unknown:
        close = difflib.get_close_matches(unknown[0], known, n=1)
        hint = f"; did you mean {close[0]}?" if close else f" (benchmarks: {', '.join(known)})"
        print(f"run_all.py: error: no benchmark {unknown[0]!r}{hint}", file=sys.stderr)
        return 2
    if args.names:
        scripts = [s for s in scripts if s.stem.removeprefix("bench_") in args.names]
    plotter = _plotter(not args.no_plots)
    env = dict(os.environ, **{ENV: str(results)})
    failures: list[str] = []
    finished: list[str] = []
    started_all = time.monotonic()
    current: subprocess.Popen | None = None
    try:
        for i, script in enumerate(scripts, 1):
            name = script.stem.removeprefix("bench_")
            print(f"[{i}/{len(scripts)}] {name} ...", flush=True)
            started = time.monotonic()
            # Its own process group: Ctrl-C reaches this runner only, which then stops
            # the benchmark (and its simulators) without a traceback from each of them.
            current = subprocess.Popen([sys.executable, str(script)], cwd=HERE.parent,
                                       env=env, start_new_session=True)
            code = current.wait()
            current = None
            if code != 0:
                failures.append(name)
            figure = None
            if plotter is not None and (results / f"{name}.json").is_file():
                figure = _plot(plotter, results / f"{name}.json", reference / f"{name}.json")
            finished.append(name)
            print(f"[{i}/{len(scripts)}] {name}: exit {code} in "
                  f"{time.monotonic() - started:.1f} s (total "
                  f"{time.monotonic() - started_all:.1f} s)"
                  + (f", figure {figure.name}" if figure else ""), flush=True)
    except KeyboardInterrupt:
        signal.signal(signal.SIGINT, signal.SIG_IGN)     # a second Ctrl-C waits too
        if current is not None:
            _stop(current)
        _summary(results)
        during = (f" during {scripts[len(finished)].stem.removeprefix('bench_')}"
                  if len(finished) < len(scripts) else "")
        print(f"interrupted{during} after {time.monotonic() - started_all:.1f} s: "
              f"{len(finished)} of {len(scripts)} benchmarks done, their figures kept in "
              f"{results}", file=sys.stderr, flush=True)
        return EXIT_INTERRUPTED
    summary = _summary(results)
    print(f"summary: {summary}")
    if args.update_reference:
        _update_reference(results, reference, [n for n in finished if n not in failures])
    if failures:
        print("failed: " + ", ".join(failures), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
