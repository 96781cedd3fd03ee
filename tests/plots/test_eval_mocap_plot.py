"""``mocapd eval-mocap --plot`` and its progress: the figure drawn from the run's own
per-frame errors, progress on stderr only where it belongs, stdout the table alone."""

from __future__ import annotations

import json
import os
import pty
import subprocess
import sys
import threading

import numpy as np
import pytest

from mocapd.cli.main import main
from mocapd.plots import errors

SHORT = ["eval-mocap", "--device", "flock", "--seconds", "2.5"]


@pytest.fixture(scope="module")
def plotted(tmp_path_factory):
    """A short Flock evaluation with --plot and --json; what the figure was given."""
    pytest.importorskip("matplotlib", reason="the figures need matplotlib "
                        "(pip install 'mocapd[plot]')")
    folder = tmp_path_factory.mktemp("eval")
    fed = {}
    real = errors.joint_error_figure

    def spy(path, times, series, rows, **kw):
        fed.update(times=times, series=series, rows=rows)
        return real(path, times, series, rows, **kw)

    patch = pytest.MonkeyPatch()
    patch.setattr(errors, "joint_error_figure", spy)
    try:
        code = main([*SHORT, "--plot", str(folder / "err.png"),
                     "--json", str(folder / "err.json")])
    finally:
        patch.undo()
    assert code == 0
    return folder, fed, json.loads((folder / "err.json").read_text())


def test_the_figure_is_a_picture_of_the_expected_size(plotted, check_picture):
    folder, fed, _ = plotted
    check_picture(folder / "err.png", errors.size_px(len(fed["rows"])))


def test_the_figure_shows_the_runs_own_errors(plotted):
    _, fed, report = plotted
    times = fed["times"]
    # one time per compared frame, over the motion (2 s still start + 2.5 s)
    assert len(times) == report["frames"]
    assert 0.0 <= times[0] < times[-1] <= 4.5 + 1e-9
    table = {j["name"]: j for j in report["joints"]}
    names = [r.name for r in fed["rows"]]
    assert names == [n for n in table if n in names]             # the table's order
    assert {n for n, j in table.items() if j["sensed"]} <= set(names)
    for row in fed["rows"]:
        joint = table[row.name]
        assert (row.rms_deg, row.max_deg) == (joint["rms_deg"], joint["max_deg"])
        assert row.kind == joint.get("status",
                                     "sensed" if joint["sensed"] else "shared (multijoint)")
        series = fed["series"][row.name]
        # the curve is what the table sums up, frame by frame
        assert np.sqrt(np.mean(series ** 2)) == pytest.approx(joint["rms_deg"], rel=1e-12)
        assert series.max() == pytest.approx(joint["max_deg"], rel=1e-12)
    # a run of a moving body has errors that change over time
    assert any(np.ptp(s) > 0 for s in fed["series"].values())


def _run(*extra: str, stderr=subprocess.PIPE) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mocapd", *SHORT, *extra],
                          stdout=subprocess.PIPE, stderr=stderr, text=True, timeout=180)


def test_piped_no_progress_unless_asked():
    quiet = _run()
    assert quiet.returncode == 0, quiet.stderr
    assert "of motion" not in quiet.stderr
    assert quiet.stdout.startswith("flock: ")        # the table, as before
    asked = _run("--progress")
    lines = [ln for ln in asked.stderr.splitlines() if "s of motion" in ln]
    assert len(lines) >= 3 and all(ln.startswith("eval-mocap flock: ") for ln in lines)
    assert "\r" not in asked.stderr                   # lines, not a redrawn one
    # the same table on stdout, with or without progress on stderr
    assert [ln.split()[:1] for ln in asked.stdout.splitlines()] == \
        [ln.split()[:1] for ln in quiet.stdout.splitlines()]


def test_progress_on_a_terminal_by_default_and_off_when_asked():
    def on_a_tty(*extra: str) -> tuple[subprocess.CompletedProcess, str]:
        master, slave = pty.openpty()
        seen = bytearray()

        def drain() -> None:
            while True:
                try:
                    chunk = os.read(master, 4096)
                except OSError:
                    return
                if not chunk:
                    return
                seen.extend(chunk)

        reader = threading.Thread(target=drain, daemon=True)
        reader.start()
        try:
            done = _run(*extra, stderr=slave)
        finally:
            os.close(slave)
            reader.join(timeout=10)
            os.close(master)
        return done, seen.decode(errors="replace")

    done, tty = on_a_tty()
    assert done.returncode == 0
    assert "s of motion" in tty and "\r" in tty and tty.endswith("\r\033[K")
    assert "of motion" not in done.stdout
    done, tty = on_a_tty("--no-progress")
    assert done.returncode == 0 and "of motion" not in tty
