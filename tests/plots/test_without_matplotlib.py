"""Without matplotlib (an install without the ``plot`` extra) every figure entry point says
so in one line with the install hint, before doing any work; the rest still runs.

matplotlib is hidden from a child Python by a meta-path finder that refuses it."""

from __future__ import annotations

import subprocess
import sys
import textwrap

from support import REPO

HINT = "pip install 'mocapd[plot]'"

HIDE = textwrap.dedent("""
    import sys

    class NoMatplotlib:
        def find_spec(self, name, path=None, target=None):
            if name == "matplotlib" or name.startswith("matplotlib."):
                raise ModuleNotFoundError(f"No module named {name!r}", name=name)
            return None

    sys.meta_path.insert(0, NoMatplotlib())
""")


def _python(code: str, *args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", HIDE + textwrap.dedent(code), *args],
                          capture_output=True, text=True, timeout=120, cwd=cwd)


def _mocapd(*args: str, cwd) -> subprocess.CompletedProcess:
    return _python("""
        import runpy
        sys.argv = ["mocapd", *sys.argv[1:]]
        runpy.run_module("mocapd", run_name="__main__", alter_sys=True)
    """, *args, cwd=cwd)


def test_the_blocker_hides_matplotlib():
    done = _python("""
        try:
            import matplotlib
        except ImportError:
            print("hidden")
    """)
    assert done.stdout.strip() == "hidden"


def test_animate_png_says_how_to_install(tmp_path):
    done = _mocapd("animate", "demo", "--png", "strip.png", cwd=tmp_path)
    assert done.returncode == 2
    err = done.stderr.strip().splitlines()
    assert len(err) == 1 and "--png" in err[0] and HINT in err[0], done.stderr
    assert not (tmp_path / "strip.png").exists()


def test_animate_without_png_still_renders(tmp_path):
    done = _mocapd("animate", "demo", "--rate", "10", "--bvh", "out.bvh", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "out.bvh").is_file()


def test_eval_mocap_plot_says_how_to_install_before_running(tmp_path):
    done = _mocapd("eval-mocap", "--seconds", "60", "--plot", "err.png", cwd=tmp_path)
    assert done.returncode == 2
    err = done.stderr.strip().splitlines()
    assert len(err) == 1 and "--plot" in err[0] and HINT in err[0], done.stderr
    assert done.stdout == ""          # refused before the 60 s motion was played


def test_the_library_raises_one_line_with_the_hint(tmp_path):
    done = _python(f"""
        import numpy as np
        from mocapd.plots.canvas import PlotUnavailable
        from mocapd.plots.errors import joint_error_figure
        try:
            joint_error_figure({str(tmp_path / "e.png")!r}, np.zeros(2), {{}}, [])
        except PlotUnavailable as exc:
            print(exc)
    """, cwd=REPO)
    assert done.returncode == 0, done.stderr
    out = done.stdout.strip().splitlines()
    assert len(out) == 1 and HINT in out[0]
