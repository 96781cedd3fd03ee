"""``make bench`` (benchmarks/run_all.py) on tiny benchmarks: the figures land in the
untracked results folder beside their JSON, the committed reference changes only when
asked, each benchmark shows its progress, and Ctrl-C stops the run cleanly."""

from __future__ import annotations

import json
import os
import pty
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest
from support import REPO, wait_until

from mocapd.plots import bench
from mocapd.plots.canvas import available

RUN_ALL = REPO / "benchmarks" / "run_all.py"
LATEST = REPO / "benchmarks" / "results" / "latest"

TINY = """
    import json
    import sys

    sys.path.insert(0, {benchmarks!r})
    from _results import result_path

    figures = {{"step_us": 12.5, "stages_us": {{"read": 3.0, "solve": 40.0}},
               "rate_hz": 50.0, "count": 3}}
    result_path({name!r}).write_text(json.dumps(figures))
    print("{name} measured")
"""

SLOW = """
    import sys
    import time
    from pathlib import Path

    Path({marker!r}).write_text(str(__import__("os").getpid()))
    while True:
        time.sleep(0.05)
"""


def _bench(folder: Path, name: str, source: str, **fields: str) -> None:
    code = textwrap.dedent(source).format(name=name, benchmarks=str(REPO / "benchmarks"),
                                          **fields)
    (folder / f"bench_{name}.py").write_text(code)


def _run(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(RUN_ALL), *args], capture_output=True,
                          text=True, timeout=120, **kw)


def _tracked_results() -> dict[str, bytes]:
    listed = subprocess.run(["git", "ls-files", "benchmarks/results"], cwd=REPO,
                            capture_output=True, text=True, check=True).stdout.split()
    return {p: (REPO / p).read_bytes() for p in listed}


@pytest.fixture
def tiny(tmp_path):
    folder = tmp_path / "benchmarks"
    folder.mkdir()
    _bench(folder, "tiny_a", TINY)
    _bench(folder, "tiny_b", TINY)
    return folder


def test_results_go_to_the_untracked_folder_and_the_reference_stays(tiny, check_picture):
    if not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    before = _tracked_results()
    summary = LATEST / "summary.json"
    kept_summary = summary.read_bytes() if summary.is_file() else None
    made = [LATEST / f"tiny_a{s}" for s in (".json", ".png")] + \
        [LATEST / f"tiny_b{s}" for s in (".json", ".png")]
    try:
        done = _run("--benchmarks", str(tiny))
        assert done.returncode == 0, done.stderr
        lines = done.stdout.splitlines()
        assert "[1/2] tiny_a ..." in lines and "[2/2] tiny_b ..." in lines
        ends = [ln for ln in lines if ln.startswith("[2/2] tiny_b: exit 0 in ")]
        assert len(ends) == 1 and "total" in ends[0]
        assert json.loads((LATEST / "tiny_a.json").read_text())["step_us"] == 12.5
        ignored = subprocess.run(["git", "check-ignore", "-q", str(LATEST / "tiny_a.json")],
                                 cwd=REPO)
        assert ignored.returncode == 0, "the results folder is not ignored by git"
        assert _tracked_results() == before
        if available():                              # matplotlib installed
            assert "[1/2] tiny_a: exit 0 in " in done.stdout and ", figure tiny_a.png" in \
                done.stdout
            figures = bench.figures(json.loads((LATEST / "tiny_a.json").read_text()))
            assert figures == {"_us": {"step_us": 12.5, "stages_us.read": 3.0,
                                       "stages_us.solve": 40.0}, "_hz": {"rate_hz": 50.0}}
            check_picture(LATEST / "tiny_a.png", bench.size_px(4, 2))
    finally:
        for path in made:
            path.unlink(missing_ok=True)
        if kept_summary is not None:
            summary.write_bytes(kept_summary)
        else:
            summary.unlink(missing_ok=True)


def test_the_reference_is_updated_only_when_asked(tiny, tmp_path):
    results, reference = tmp_path / "latest", tmp_path / "reference"
    reference.mkdir()
    folders = ("--benchmarks", str(tiny), "--results", str(results),
               "--reference", str(reference))
    assert _run(*folders, "tiny_a").returncode == 0
    assert (results / "tiny_a.json").is_file() and not (results / "tiny_b.json").exists()
    assert list(reference.iterdir()) == []
    done = _run(*folders, "tiny_a", "--update-reference", "--no-plots")
    assert done.returncode == 0, done.stderr
    assert json.loads((reference / "tiny_a.json").read_text())["rate_hz"] == 50.0
    assert "tiny_a" in json.loads((reference / "summary.json").read_text())["results"]
    assert "reference updated" in done.stdout


def test_every_benchmark_writes_to_the_run_folder():
    # a benchmark that builds its own path into benchmarks/results/ would rewrite the
    # committed reference on every run
    for script in sorted((REPO / "benchmarks").glob("bench_*.py")):
        source = script.read_text()
        assert "from _results import" in source, f"{script.name} does not use _results"
        assert '"results"' not in source, f"{script.name} builds its own results path"


def test_a_unit_is_the_nearest_key_that_names_one():
    assert bench.figures({"stages_us": {"read": 2.0}, "frames_per_s": 9.0, "wait_s": 0.5,
                          "count": 4, "ok": True, "name": "x"}) == {
        "_us": {"stages_us.read": 2.0}, "_per_s": {"frames_per_s": 9.0},
        "_s": {"wait_s": 0.5}}


def test_a_reference_of_another_setup_is_named_not_compared() -> None:
    run = {"rig": "performer", "actions": "layered", "median_us": 900.0}
    assert bench.setup_differences(run, {"rig": "performer", "actions": "layered"}) == []
    assert bench.setup_differences(run, {"rig": "performer"}) == [
        "actions: layered / not said"]
    assert bench.setup_differences(run, {"rig": "static", "actions": "live"}) == [
        "rig: performer / static", "actions: layered / live"]
    # a key the run does not have says nothing about the reference
    assert bench.setup_differences({"median_us": 1.0}, {"rig": "static"}) == []


def test_an_unknown_benchmark_is_one_line_with_a_suggestion(tiny):
    done = _run("--benchmarks", str(tiny), "tiny_ax")
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        "run_all.py: error: no benchmark 'tiny_ax'; did you mean tiny_a?"]


def test_ctrl_c_stops_cleanly_and_keeps_what_finished(tiny, tmp_path):
    marker = tmp_path / "slow.pid"
    _bench(tiny, "tiny_c_slow", SLOW, marker=str(marker))
    results = tmp_path / "latest"
    proc = subprocess.Popen([sys.executable, str(RUN_ALL), "--benchmarks", str(tiny),
                             "--results", str(results), "--no-plots"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        assert wait_until(lambda: marker.is_file() and marker.read_text(), timeout=60)
        slow_pid = int(marker.read_text())
        # Ctrl-C: the terminal signals its whole foreground process group
        os.killpg(proc.pid, signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130
    assert err.strip().splitlines() == [err.strip()]       # one line
    assert err.startswith("interrupted during tiny_c_slow after ")
    assert "2 of 3 benchmarks done" in err and "Traceback" not in out + err
    assert {p.name for p in results.iterdir()} == {"tiny_a.json", "tiny_b.json",
                                                   "summary.json"}
    summary = json.loads((results / "summary.json").read_text())
    assert set(summary["results"]) == {"tiny_a", "tiny_b"}
    with pytest.raises(ProcessLookupError):
        os.kill(slow_pid, 0)                     # the running benchmark was stopped


#: runs its arguments with its stdin, a terminal, as its controlling terminal (in a
#: session of its own): Ctrl-C typed on that terminal reaches its process group
ON_A_TERMINAL = """
import fcntl, os, sys, termios
fcntl.ioctl(0, termios.TIOCSCTTY, 0)
os.execvp(sys.argv[1], sys.argv[1:])
"""


@pytest.mark.skipif(shutil.which("make") is None, reason="no make on this machine")
def test_ctrl_c_in_make_bench_shows_the_runners_line_only(tiny, tmp_path):
    """``make bench`` on a terminal, Ctrl-C typed while a benchmark runs: the runner's one
    line, no ``make: *** ... Interrupt`` (or ``Error 130``) line from make, and make ends
    by the SIGINT (status 130 in the shell)."""
    marker = tmp_path / "slow.pid"
    _bench(tiny, "tiny_c_slow", SLOW, marker=str(marker))
    results = tmp_path / "latest"
    args = f"--benchmarks {tiny} --results {results} --no-plots"
    master, slave = pty.openpty()
    seen = bytearray()

    def drain() -> None:
        while True:
            try:
                chunk = os.read(master, 4096)
            except OSError:  # the terminal closed: every process on it ended
                return
            if not chunk:
                return
            seen.extend(chunk)

    # -o: the venv's stamp counts as made (no reinstall), BIN: this interpreter's venv
    proc = subprocess.Popen(
        [sys.executable, "-c", ON_A_TERMINAL, "make", "--no-print-directory", "-o",
         ".venv/.installed-stamp", "bench", f"BIN={Path(sys.executable).parent}",
         f"BENCH_ARGS={args}"], cwd=REPO, stdin=slave, stdout=slave, stderr=slave,
        start_new_session=True)
    os.close(slave)
    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    try:
        assert wait_until(lambda: marker.is_file() and marker.read_text(), timeout=60), (
            bytes(seen).decode(errors="replace"))
        slow_pid = int(marker.read_text())
        os.write(master, b"\x03")             # Ctrl-C, as typed
        proc.wait(timeout=60)
        reader.join(timeout=10)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        os.close(master)
    text = bytes(seen).decode(errors="replace")
    lines = [ln.strip() for ln in text.replace("^C", "").splitlines() if ln.strip()]
    assert lines[-1].startswith("interrupted during tiny_c_slow after "), lines
    assert "2 of 3 benchmarks done" in lines[-1]
    assert not any(ln.startswith("make") for ln in lines), lines
    assert "Interrupt" not in text and "Error" not in text and "Traceback" not in text
    assert proc.returncode == -signal.SIGINT      # the shell shows 130
    assert {p.name for p in results.iterdir()} == {"tiny_a.json", "tiny_b.json",
                                                   "summary.json"}
    with pytest.raises(ProcessLookupError):
        os.kill(slow_pid, 0)                     # the running benchmark was stopped


HIDE = """
import runpy
import sys

class NoMatplotlib:
    def find_spec(self, name, path=None, target=None):
        if name == "matplotlib" or name.startswith("matplotlib."):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None

sys.meta_path.insert(0, NoMatplotlib())
sys.path.insert(0, sys.argv[1])
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0] + "/run_all.py", run_name="__main__")
"""


def test_without_matplotlib_the_json_is_written_and_one_line_says_why(tiny, tmp_path):
    results = tmp_path / "latest"
    done = subprocess.run([sys.executable, "-c", HIDE, str(REPO / "benchmarks"),
                           "--benchmarks", str(tiny), "--results", str(results), "tiny_a"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    notes = [ln for ln in done.stdout.splitlines() if ln.startswith("plots:")]
    assert notes == ["plots: figures need matplotlib, which is not installed: "
                     "pip install 'mocapd[plot]'; JSON only"]
    assert (results / "tiny_a.json").is_file() and not (results / "tiny_a.png").exists()
