"""Installing the out-of-tree plugin fixture (``tests/data/plugin_pkg``) as a user would."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

from support import DATA

PLUGIN_PROJECT = DATA / "plugin_pkg"


def pip_install(project: Path, target: Path) -> None:
    """``pip install`` ``project`` into ``target`` (``--target`` so the shared environment
    is left alone; no network: no deps, no build isolation). The project is copied first
    so that the build leaves nothing in the source tree."""
    copy = target.parent / f"{target.name}-src"
    shutil.copytree(project, copy, ignore=shutil.ignore_patterns("build", "*.egg-info"))
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
         "--no-build-isolation", "--no-index", "--target", str(target), str(copy)],
        check=True, capture_output=True, timeout=120)
