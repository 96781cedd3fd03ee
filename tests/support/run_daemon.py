"""``mocapd run`` in a child process on a rig of one simulated Flock and a breathing agent:
start it, wait for its device to reach a state, signal it and time its exit.

The signal tests (``tests/daemon/test_daemon_signals.py``) check what a stop does;
``benchmarks/bench_shutdown.py`` times it with the same harness.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from types import TracebackType

from mocapd.protocol import ControlClient

from . import wait_until


def flock_rig(tmp: Path, port: str, control: str, publish: str, *, device: str = "",
              settings: str = "") -> Path:
    """``tmp/rig.toml``: a one-bird Flock on ``port`` (short waits; ``device``: more keys
    of its ``[[devices]]`` table, ``settings``: of its ``[devices.settings]``) and agent
    ``alice`` breathing."""
    rig = tmp / "rig.toml"
    rig.write_text(f"""
[daemon]
control = "{control}"
publish = "{publish}"
[[devices]]
name = "flock"
model = "flock"
short_waits = true
{device}
[devices.link]
port = "{port}"
[devices.settings]
{settings}
[[agents]]
name = "alice"
[[agents.actions]]
kind = "breathing"
name = "breath"
start = true
""", encoding="utf-8")
    return rig


def device_state(client: ControlClient) -> str:
    """The first device's state, or ``""`` while the daemon does not answer yet."""
    try:
        return client.status().devices[0].state
    except Exception:  # not serving yet
        return ""


class RunningDaemon:
    """``mocapd run --config RIG`` in a child process (stderr kept; ``stdout`` as given)
    and a control client on ``control``. As a context manager it kills the process if it
    still runs at the end."""

    def __init__(self, rig: Path, control: str, *, stdout: int | None = subprocess.PIPE,
                 client_timeout: float = 2.0) -> None:
        self.process = subprocess.Popen(
            [sys.executable, "-m", "mocapd", "run", "--config", str(rig)],
            stdout=stdout, stderr=subprocess.PIPE, text=True)
        self.client = ControlClient(control, timeout=client_timeout)

    def wait_for_state(self, state: str, timeout: float = 60.0) -> None:
        """Return once the device is in ``state``; RuntimeError (with the daemon's stderr
        if it ended) when the process ends or ``timeout`` passes first."""
        wait_until(lambda: device_state(self.client) == state
                   or self.process.poll() is not None, timeout)
        if self.process.poll() is not None:
            _, err = self.process.communicate()
            raise RuntimeError(f"mocapd run ended with {self.process.returncode}: {err}")
        now = device_state(self.client)
        if now != state:
            raise RuntimeError(f"the device did not reach {state} in {timeout} s (it is "
                               f"{now or 'not answering'})")

    def stop_by(self, signum: int, timeout: float) -> tuple[float, str]:
        """Send ``signum``; the seconds from the signal to the exit and the daemon's
        stderr (``subprocess.TimeoutExpired`` if it runs on for ``timeout``)."""
        sent = time.monotonic()
        self.process.send_signal(signum)
        _, err = self.process.communicate(timeout=timeout)
        return time.monotonic() - sent, err

    def close(self) -> None:
        self.client.close()
        if self.process.poll() is None:
            self.process.kill()
            self.process.communicate(timeout=5)

    def __enter__(self) -> RunningDaemon:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
