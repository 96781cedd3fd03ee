"""A Python snippet in a child process with the compiled-kernel switch as a test asks
(``mocapd.jit``'s variable removed, then ``env`` set): what processes with the switch off
import and which paths they run."""

from __future__ import annotations

import os
import subprocess
import sys

from mocapd import jit


def run_python(code: str, **env: str) -> str:
    """Run ``code`` with ``python -c``; its stripped stdout (AssertionError with its
    stderr if it fails)."""
    environ = {k: v for k, v in os.environ.items() if k != jit.ENV}
    environ.update(env)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=environ, timeout=170, check=False)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()
