"""Fixtures every room's tests share: the humanoid, free ports and waiting on events.

Helpers that are not fixtures (the byte vectors of the Polhemus manuals, a tiny
simulated serial device) live in ``tests/support``.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
from support import free_port as _free_port
from support import wait_until as _wait_until

from mocapd.animation.skeleton import Skeleton
from mocapd.models.humanoid import build_humanoid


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
