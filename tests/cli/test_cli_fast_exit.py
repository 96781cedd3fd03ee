"""The console script's end: where numba was loaded the process ends after the exit
handlers and a flush of the standard streams, without the interpreter's teardown (about
0.3 s with numba's modules): nothing printed or registered is lost, and the exit status
is the command's."""

from __future__ import annotations

import subprocess
import sys

import pytest

SCRIPT = """
import atexit, sys
from mocapd.cli.main import fast_exit
atexit.register(lambda: print("handler ran", flush=True))
print("buffered", end="")
sys.stderr.write("to stderr")
fast_exit({code})
"""


@pytest.mark.parametrize(("code", "status"), [("3", 3), ("0", 0), ("None", 0),
                                              ("'a message'", 1)])
def test_fast_exit_runs_the_handlers_flushes_and_keeps_the_status(code, status):
    done = subprocess.run([sys.executable, "-c", SCRIPT.format(code=code)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == status
    assert done.stdout == "bufferedhandler ran\n"
    assert done.stderr.startswith("to stderr")
    if code == "'a message'":
        assert "a message" in done.stderr


def test_the_console_script_keeps_a_usage_errors_status():
    done = subprocess.run([sys.executable, "-m", "mocapd", "sim", "flock", "--rate", "nan"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert done.stderr.strip().endswith("(see mocapd sim flock --help)")
