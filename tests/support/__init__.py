"""Helpers that tests of several rooms share (the fixtures are in ``tests/conftest.py``)."""

import socket
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

#: the repository's root folder
REPO = Path(__file__).resolve().parents[2]
#: the tests' data files
DATA = REPO / "tests" / "data"


def wait_until(predicate: Callable[[], object], timeout: float = 10.0,
               interval: float = 0.005) -> bool:
    """Poll ``predicate`` until it is true or ``timeout`` seconds have passed; whether it
    became true. Deadlines are generous on purpose: a loaded machine may be slow, never a
    reason to fail, and a passing test returns as soon as the event has happened."""
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return bool(predicate())
        time.sleep(interval)


def signal_when(proc: subprocess.Popen, ready: Callable[[], object], signum: int,
                timeout: float = 60.0, check: Callable[[], None] | None = None) -> str:
    """Once ``ready()`` (or ``proc`` ended first: a failure), run ``check`` (assertions),
    send ``signum`` to ``proc`` (a command run with ``stderr=PIPE, text=True``) and return
    its stderr when it has ended; it is killed if it is still running after that."""
    try:
        wait_until(lambda: proc.poll() is not None or ready(), timeout)
        if check is not None:
            check()
        assert proc.poll() is None, proc.communicate()[1] if proc.stderr else "ended early"
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    return err


def signal_when_grown(proc: subprocess.Popen, path: Path, signum: int,
                      size: int = 4000, timeout: float = 60.0) -> str:
    """:func:`signal_when` the recording at ``path`` has ``size`` bytes."""
    return signal_when(proc, lambda: path.exists() and path.stat().st_size >= size, signum,
                       timeout)


def waving_alice_config() -> Any:
    """A daemon's config on free loopback ports, publishing agent alice at 50 Hz, her left
    upper arm waving (an oscillate action)."""
    from mocapd.daemon.config import ActionConfig, AgentConfig, Config, DaemonSettings

    return Config(
        daemon=DaemonSettings(control="tcp://127.0.0.1:0", publish="tcp://127.0.0.1:0",
                              rate=50.0),
        agents=[AgentConfig(name="alice", actions=[
            ActionConfig(kind="oscillate", name="wave", start=True, duration=0.0,
                         params={"parts": ["L_U_ARM"], "amplitude": 0.4, "frequency": 1.0})])])


def free_port() -> int:
    """A TCP port on loopback that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
