"""Fixtures every room's tests share: the humanoid, free ports and waiting on events.

Helpers that are not fixtures (the byte vectors of the Polhemus manuals, a tiny
simulated serial device) live in ``tests/support``.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator

import pytest
from support import free_port as _free_port
from support import wait_until as _wait_until

from mocapd.animation.skeleton import Skeleton
from mocapd.models.humanoid import build_humanoid

#: how long a device's reader thread may take to end after its test
DEVICE_THREAD_GRACE_S = 10.0


def pytest_configure(config: pytest.Config) -> None:
    """A suite started in the background by a non-interactive shell (``cmd &``) inherits
    SIGINT ignored, and so would every command it starts: the tests that stop one with
    Ctrl-C would wait in vain. Python's own handler is reset to the default in a child,
    so restoring it here gives the children a deliverable SIGINT."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    _cache_bytecode()


def _cache_bytecode() -> None:
    """An environment that forbids bytecode caches (``PYTHONDONTWRITEBYTECODE``, set in
    many container images) has every test process compile the package's sources again
    when it imports them (0.3 s of CPU a ``python -m mocapd``; the suite starts over a
    hundred) and pytest rewrite every test module's asserts anew. The suite caches them
    as Python does by default: ``__pycache__`` next to the sources (ignored by git,
    where numba keeps its compiled kernels too), for this process and its children."""
    sys.dont_write_bytecode = False
    os.environ.pop("PYTHONDONTWRITEBYTECODE", None)


@pytest.fixture(scope="session")
def humanoid() -> Skeleton:
    """The default 128-DOF humanoid (immutable, so one serves the whole session)."""
    return build_humanoid()


@pytest.fixture(scope="session")
def skeleton(humanoid: Skeleton) -> Skeleton:
    """The skeleton a test animates: the default humanoid unless a module overrides it."""
    return humanoid


@pytest.fixture
def free_port() -> Callable[[], int]:
    """A function that returns a TCP port on loopback that nothing listens on."""
    return _free_port


@pytest.fixture
def wait_until() -> Callable[..., bool]:
    """``wait_until(predicate, timeout=10.0)``: poll until true or the deadline; whether
    it became true. Synchronise on events with it, never with a fixed sleep."""
    return _wait_until


def _device_threads() -> set[threading.Thread]:
    return {t for t in threading.enumerate()
            if t.name.startswith("mocapd-device-") and t.is_alive()}


@pytest.fixture(autouse=True)
def _no_device_outlives_its_test() -> Iterator[None]:
    """A device a test started (not one of a wider-scoped fixture's) is stopped by its
    end: a reader thread left running goes on reopening a port that is gone, logging
    into later tests and the end of the run."""
    before = _device_threads()
    yield
    left = _device_threads() - before
    if left and not _wait_until(lambda: not any(t.is_alive() for t in left),
                                DEVICE_THREAD_GRACE_S):
        pytest.fail("device reader threads outlived the test (a Device not stopped): "
                    + ", ".join(sorted(t.name for t in left if t.is_alive())))
