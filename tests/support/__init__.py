"""Helpers that tests of several rooms share (the fixtures are in ``tests/conftest.py``)."""

import socket
import time
from collections.abc import Callable
from pathlib import Path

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


def free_port() -> int:
    """A TCP port on loopback that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
