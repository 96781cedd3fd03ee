"""Kernels that call kernels (``mocapd.jit``): a helper named as a global of the caller's
module is compiled into the caller, from Python the caller runs the helpers' Python, and
numba's cache never serves a caller's machine code after an edit of a helper in another
file (numba itself stamps a cache entry with the caller's own file only).

The kernels are written into a package of their own under ``tmp_path``, so that the cache
files (next to their sources) and the edits are the test's alone.
"""

from __future__ import annotations

import importlib.util
import textwrap
from pathlib import Path

import pytest
from support.kernel_package import HELPER, write_kernel_package
from support.python_process import run_python

pytestmark = pytest.mark.skipif(importlib.util.find_spec("numba") is None,
                                reason="numba is not installed")

#: builds the caller in a fresh process: its value at 1.5, then whether it was loaded
#: from numba's cache (a hit) rather than compiled
PROBE = """\
import sys
sys.path.insert(0, {root!r})
from kernels_under_test.caller import twice_scaled
compiled = twice_scaled.compiled()
hits = sum(compiled.stats.cache_hits.values())
print(compiled(1.5), twice_scaled(1.5), "hit" if hits else "compiled")
"""


def _probe(root: Path) -> tuple[float, float, str]:
    # no .pyc: an edit within the second of the last import, of the same size, would be
    # missed by Python's own check of its bytecode cache (not numba's, under test here)
    code = textwrap.dedent(PROBE.format(root=str(root)))
    compiled, python, how = run_python(code, PYTHONDONTWRITEBYTECODE="1").split()
    return float(compiled), float(python), how


def test_a_kernel_runs_its_helper_of_another_module_compiled_and_in_python(
        tmp_path: Path) -> None:
    write_kernel_package(tmp_path, factor=3)
    assert _probe(tmp_path) == (9.0, 9.0, "compiled")
    # the next process loads the caller (its helper inside) from the cache
    assert _probe(tmp_path) == (9.0, 9.0, "hit")


def test_an_edited_helper_of_another_file_is_never_run_stale_from_the_cache(
        tmp_path: Path) -> None:
    package = write_kernel_package(tmp_path, factor=3)
    assert _probe(tmp_path)[:2] == (9.0, 9.0)
    # the caller's file untouched (numba's own stamp of the entry still matches)
    (package / "helper.py").write_text(HELPER.format(factor=5))
    assert _probe(tmp_path) == (15.0, 15.0, "compiled")
    assert _probe(tmp_path) == (15.0, 15.0, "hit")


def test_a_helper_reaches_the_caller_through_helpers_of_its_own(tmp_path: Path) -> None:
    """The stamp covers every file a caller reaches, not only its direct helpers'."""
    package = write_kernel_package(tmp_path, factor=3)
    (package / "inner.py").write_text("from mocapd import jit\n\n\n@jit.njit()\n"
                                      "def offset(x):\n    return x + 1.0\n")
    (package / "helper.py").write_text(
        "from mocapd import jit\nfrom kernels_under_test.inner import offset\n\n\n"
        "@jit.njit()\ndef scaled(x):\n    return offset(x) * 3\n")
    assert _probe(tmp_path)[:2] == (15.0, 15.0)
    (package / "inner.py").write_text("from mocapd import jit\n\n\n@jit.njit()\n"
                                      "def offset(x):\n    return x + 2.0\n")
    assert _probe(tmp_path) == (21.0, 21.0, "compiled")
