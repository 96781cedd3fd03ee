"""``mocapd.jit``'s kernels that call kernels (the live-mocap usual frame's one call).

A kernel declared with ``calls`` runs its callees inside its own compiled call, is
built after them, loads from numba's cache in a later process, and is compiled anew
when a callee's source changes (numba's own cache would keep the caller's stale copy of
the callee's code: it notices the caller's file only).
"""

from __future__ import annotations

import importlib.util
import textwrap

import pytest
from support.python_process import run_python

pytestmark = pytest.mark.skipif(importlib.util.find_spec("numba") is None,
                                reason="numba is not installed")

_CALLEE = '''
from mocapd import jit


@jit.njit("float64(float64)")
def twice(x):
    return {factor} * x
'''

_CALLER = '''
from callee import twice

from mocapd import jit


@jit.njit("float64(float64, float64)", calls=(twice,))
def plus_twice(x, y):
    return x + twice(y)
'''

_PROBE = '''
import sys
sys.path.insert(0, {folder!r})
import caller
compiled = caller.plus_twice.compiled()
print(compiled(1.0, 2.0), sum(compiled.stats.cache_hits.values()),
      caller.twice._compiled is not None)
'''


def test_a_kernel_calls_kernels_and_is_cached_on_their_sources(tmp_path):
    (tmp_path / "callee.py").write_text(_CALLEE.format(factor="2.0"))
    (tmp_path / "caller.py").write_text(_CALLER)
    probe = textwrap.dedent(_PROBE.format(folder=str(tmp_path)))
    assert run_python(probe) == "5.0 0 True"           # compiled, callee first
    assert run_python(probe) == "5.0 1 True"           # loaded from the cache
    (tmp_path / "callee.py").write_text(_CALLEE.format(factor="3.0"))
    assert run_python(probe) == "7.0 0 True"           # the callee changed: compiled
    assert run_python(probe) == "7.0 1 True"


def test_with_the_switch_off_neither_is_built(tmp_path):
    (tmp_path / "callee.py").write_text(_CALLEE.format(factor="2.0"))
    (tmp_path / "caller.py").write_text(_CALLER)
    probe = textwrap.dedent(f'''
        import sys
        sys.path.insert(0, {str(tmp_path)!r})
        import caller
        print(caller.plus_twice.compiled(), caller.twice._compiled, "numba" in sys.modules)
        ''')
    assert run_python(probe, MOCAPD_JIT="0") == "None None False"
