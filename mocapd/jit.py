"""Compiled per-frame kernels: the one place that imports numba, and the switch.

At a tracker's frame rate every frame runs with cold caches, where each numpy call costs
several times its hot figure; a kernel compiled by numba does a stage's work in one call.
A module declares its kernel with :func:`njit` (plain Python on arrays and scalars) and
asks :meth:`Kernel.compiled` for the compiled function where it sets up the per-frame
work; None means the module's numpy path runs instead. That is so when ``MOCAPD_JIT=0``
is in the environment or numba cannot be imported.

numba is imported on the first :meth:`Kernel.compiled` (not at ``import mocapd``), so a
process that runs no kernel does not pay its import. Kernels are compiled with
``cache=True``: the first process compiles (seconds), later ones load the machine code
from numba's cache (next to the module's source, or numba's user-wide cache directory).
"""

from __future__ import annotations

import importlib.util
import os
import threading
from collections.abc import Callable
from typing import Any, Generic, TypeVar

__all__ = ["ENV", "Kernel", "enabled", "njit"]

#: the environment variable of the switch: "0" runs the numpy paths
ENV = "MOCAPD_JIT"

F = TypeVar("F", bound=Callable[..., Any])

_lock = threading.Lock()
_numba: Any = None
_numba_failed = False


def _import_numba() -> Any:
    """The numba module, imported on first use; None if it cannot be imported."""
    global _numba, _numba_failed
    with _lock:
        if _numba is None and not _numba_failed:
            try:
                import numba
            except ImportError:  # not installed, or built against another numpy
                _numba_failed = True
            else:
                _numba = numba
        return _numba


def enabled() -> bool:
    """Whether compiled kernels run: ``MOCAPD_JIT`` is not "0" and numba is importable.

    Read anew on each call (a kernel's user decides once, where it sets up). Does not
    import numba: whether it is installed is looked up; a failed import (see
    :meth:`Kernel.compiled`) turns the answer to False.
    """
    if os.environ.get(ENV, "").strip() == "0" or _numba_failed:
        return False
    return _numba is not None or importlib.util.find_spec("numba") is not None


class Kernel(Generic[F]):
    """A numba kernel built on first request: see :func:`njit`.

    ``py_func`` is the plain Python function (what the kernel computes, slowly).
    """

    def __init__(self, function: F, signature: str | None = None) -> None:
        self.py_func = function
        self.signature = signature
        self._compiled: F | None = None
        self.__doc__ = function.__doc__
        self.__name__ = function.__name__

    def compiled(self) -> F | None:
        """The compiled function, or None when JIT is off (see :func:`enabled`).

        The first call in a process imports numba and loads the kernel from numba's cache
        (or compiles it, the first time on a machine). With a signature that is all: the
        compiled function takes the arguments the signature accepts and compiles nothing
        more (a call of the kernel is never a compile); without, each new combination of
        argument types is compiled (or loaded) on its first call.
        """
        if not enabled():
            return None
        if self._compiled is None:
            numba = _import_numba()
            if numba is None:
                return None
            with _lock:
                if self._compiled is None:
                    self._compiled = self._build(numba)
        return self._compiled

    def _build(self, numba: Any) -> F:
        args = () if self.signature is None else (self.signature,)
        try:
            return numba.njit(*args, cache=True)(self.py_func)
        except RuntimeError as exc:
            # numba found no writable cache place (a read-only install and no user
            # cache directory): compiled in every process instead of loaded
            if "cannot cache" not in str(exc):
                raise
            return numba.njit(*args)(self.py_func)


def njit(signature: str | None = None) -> Callable[[F], Kernel[F]]:
    """Decorator: the function a compiled kernel (numba ``njit``, ``cache=True``), built
    on the first :meth:`Kernel.compiled`.

    ``signature``: numba's signature string (numba's type names, evaluated by numba when
    the kernel is built, so that the declaring module need not import numba), e.g.
    ``"void(float64[::1], intp)"``; ``Array(float64, 1, 'A', readonly=True)`` accepts
    every float64 vector, writable or not, of any layout.
    """

    def declare(function: F) -> Kernel[F]:
        return Kernel(function, signature)

    return declare
