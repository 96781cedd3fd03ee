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

A kernel may call another one, a helper (usually declared without a signature, compiled
for the caller's argument types into the caller's machine code): the caller names it as
a global of its module (``from mocapd.animation.kinematics import affine_fk``, not
``kinematics.affine_fk``). When the caller is built, the helpers it names (and theirs)
are built first and their numba functions stand in for the :class:`Kernel` objects.
numba's cache checks only the caller's own source file; for a helper of another file, the
caller's cache entry is also stamped with that file's contents, so that an edit of the
helper is never run as the stale machine code of the caller. Called from Python, a
kernel runs its Python function (its helpers theirs).
"""

from __future__ import annotations

import hashlib
import importlib.util
import inspect
import os
import threading
import types
from collections.abc import Callable
from typing import Any, Generic, TypeVar

__all__ = ["ENV", "Kernel", "enabled", "njit"]

#: the environment variable of the switch: "0" runs the numpy paths
ENV = "MOCAPD_JIT"

F = TypeVar("F", bound=Callable[..., Any])

# reentrant: a kernel's build builds its helpers
_lock = threading.RLock()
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

    def __call__(self, *args: Any) -> Any:
        """The Python function's result (slowly; :meth:`compiled` for the kernel)."""
        return self.py_func(*args)

    def helpers(self) -> dict[str, Kernel[Any]]:
        """The kernels this one calls: the :class:`Kernel` globals its code names."""
        names = self.py_func.__code__.co_names
        module = self.py_func.__globals__
        return {name: module[name] for name in names
                if isinstance(module.get(name), Kernel)}

    def source_files(self) -> set[str]:
        """The source files of this kernel and of every helper it reaches."""
        files = {inspect.getfile(self.py_func)}
        seen: set[int] = {id(self)}
        todo = list(self.helpers().values())
        while todo:
            helper = todo.pop()
            if id(helper) in seen:
                continue
            seen.add(id(helper))
            files.add(inspect.getfile(helper.py_func))
            todo.extend(helper.helpers().values())
        return files

    def _build(self, numba: Any) -> F:
        helpers = self.helpers()
        function = self.py_func
        if helpers:
            # the same code on a copy of the module's globals, the helpers' numba
            # functions in place of their Kernel objects (numba reads globals when it
            # compiles: the copy is all it sees)
            scope = dict(function.__globals__)
            for name, helper in helpers.items():
                built = helper.compiled()
                if built is None:  # (numba went away between two builds)
                    raise RuntimeError(f"kernel {self.__name__}: helper {name} did not build")
                scope[name] = built
            function = types.FunctionType(function.__code__, scope, function.__name__,
                                          function.__defaults__, function.__closure__)
            function.__qualname__ = self.py_func.__qualname__
            function.__doc__ = self.py_func.__doc__
        own = inspect.getfile(self.py_func)
        others = sorted(self.source_files() - {own})
        dispatcher = numba.njit(function)  # nothing compiled yet
        _enable_cache(dispatcher, others)
        if self.signature is not None:
            dispatcher.compile(self.signature)
            dispatcher.disable_compile()
        return dispatcher


def _file_digest(path: str) -> bytes:
    with open(path, "rb") as source:
        return hashlib.sha256(source.read()).digest()


def _enable_cache(dispatcher: Any, other_files: list[str]) -> None:
    """numba's cache for ``dispatcher``, stamped with ``other_files`` too (the sources of
    helpers in other files); left off if that stamp cannot be set (numba's cache index
    is not public API: then compiled in every process, never loaded stale) or numba
    finds no writable cache place (a read-only install and no user cache directory)."""
    try:
        dispatcher.enable_caching()
    except RuntimeError as exc:
        if "cannot cache" not in str(exc):
            raise
        return
    if not other_files:
        return
    index = getattr(dispatcher._cache, "_cache_file", None)
    if index is None or not hasattr(index, "_source_stamp"):
        dispatcher._cache = importlib.import_module("numba.core.caching").NullCache()
        return
    index._source_stamp = (index._source_stamp,
                           *((path, _file_digest(path)) for path in other_files))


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
