"""The calling thread's name as the operating system shows it (``top -H``, ``ps -L``,
``/proc/<pid>/task/<tid>/comm``): Python 3.11 names its threads for Python only, so
every thread of the daemon would show as ``python``.

Linux only (``prctl(PR_SET_NAME)``; at most 15 bytes, longer names cut); elsewhere, or
without a C library to call, nothing happens.
"""

from __future__ import annotations

import ctypes
import sys

#: prctl's option that names the calling thread
_PR_SET_NAME = 15
#: the longest name the kernel keeps (TASK_COMM_LEN less its NUL)
MAX_BYTES = 15

_prctl = None
if sys.platform.startswith("linux"):
    try:
        # the process's own symbols, the C library's among them (ctypes.util.find_library
        # would run ldconfig in a child process at every import)
        _prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        _prctl = None


def name_os_thread(name: str) -> None:
    """Name the calling thread ``name`` for the operating system (its first 15 bytes,
    UTF-8); the Python thread's own name is left as it is."""
    if _prctl is None:
        return
    raw = name.encode("utf-8", "replace")[:MAX_BYTES]
    _prctl(_PR_SET_NAME, ctypes.c_char_p(raw), 0, 0, 0)


__all__ = ["MAX_BYTES", "name_os_thread"]
