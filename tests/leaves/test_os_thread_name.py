"""``mocapd.os_thread_name``: the operating system's name of the calling thread."""

from __future__ import annotations

import sys
import threading
from pathlib import Path

import pytest

from mocapd.os_thread_name import MAX_BYTES, name_os_thread

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="Linux's thread names")


def _named(name: str) -> tuple[str, str]:
    """(the OS name, the Python name) of a thread that named itself ``name``."""
    seen: list[tuple[str, str]] = []

    def run() -> None:
        name_os_thread(name)
        comm = Path(f"/proc/self/task/{threading.get_native_id()}/comm").read_text()
        seen.append((comm.rstrip("\n"), threading.current_thread().name))

    thread = threading.Thread(target=run, name="python-name")
    thread.start()
    thread.join(30.0)
    return seen[0]


def test_a_thread_names_itself_for_the_system_and_keeps_its_python_name():
    assert _named("dev:flock") == ("dev:flock", "python-name")


def test_a_long_name_is_cut_to_what_the_kernel_keeps():
    assert _named("dev:a-very-long-device-name")[0] == "dev:a-very-long-device-name"[:MAX_BYTES]
    assert MAX_BYTES == 15
