"""A package of two kernels (``mocapd.jit``) written under a test's folder: a caller in
one module and the helper it calls in another, so that numba's cache files (next to their
sources) and any edit of them are that test's alone."""

from __future__ import annotations

from pathlib import Path

#: the package's name (its folder under the root given)
NAME = "kernels_under_test"

HELPER = """\
from mocapd import jit


@jit.njit()
def scaled(x):
    return x * {factor}
"""

CALLER = """\
from mocapd import jit
from kernels_under_test.helper import scaled


@jit.njit("float64(float64)")
def twice_scaled(x):
    return 2.0 * scaled(x)
"""


def write_kernel_package(root: Path, factor: int = 3) -> Path:
    """``root/kernels_under_test``: ``caller.twice_scaled(x)`` is ``2 * helper.scaled(x)``,
    which is ``x * factor``; returns the package's folder."""
    package = root / NAME
    package.mkdir(exist_ok=True)
    (package / "__init__.py").write_text("")
    (package / "helper.py").write_text(HELPER.format(factor=factor))
    (package / "caller.py").write_text(CALLER)
    return package
