"""Installing the out-of-tree plugin fixture (``tests/data/plugin_pkg``) as a user would."""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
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


@contextmanager
def installed_plugins(tmp_path: Path) -> Iterator[Path]:
    """The fixture's plugins installed under ``tmp_path`` and on ``sys.path`` while the
    block runs (the entry points read again on the way in and out)."""
    from mocapd.animation import plugins

    target = tmp_path / "site"
    pip_install(PLUGIN_PROJECT, target)
    sys.path.insert(0, str(target))
    plugins.refresh()
    try:
        yield target
    finally:
        sys.path.remove(str(target))
        sys.modules.pop("mocapd_wave_plugin", None)
        plugins.refresh()
