"""Where benchmark figures go: an untracked folder, never the committed reference.

A run writes ``benchmarks/results/latest/<name>.json`` (ignored by git), or the folder
``MOCAPD_BENCH_RESULTS`` names (``run_all.py`` sets it for the scripts it starts). The
committed figures in ``benchmarks/results/<name>.json`` are the reference; only
``run_all.py --update-reference`` replaces them.
"""

from __future__ import annotations

import os
from pathlib import Path

HERE = Path(__file__).resolve().parent
#: the committed reference figures
REFERENCE = HERE / "results"
#: the default folder of a run's figures (in .gitignore)
LATEST = REFERENCE / "latest"
#: the environment variable naming another folder for a run's figures
ENV = "MOCAPD_BENCH_RESULTS"


def results_dir() -> Path:
    """The folder this run writes its figures to (created)."""
    folder = Path(os.environ.get(ENV) or LATEST)
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def result_path(name: str) -> Path:
    """Where benchmark ``name`` writes its JSON (``<results_dir>/<name>.json``)."""
    return results_dir() / f"{name}.json"


def reference_path(name: str) -> Path:
    """The committed reference JSON of benchmark ``name`` (may not exist)."""
    return REFERENCE / f"{name}.json"
