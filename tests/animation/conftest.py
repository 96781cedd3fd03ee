"""Fixtures of the animation tests: the two paths of the per-frame forward kinematics."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from mocapd import jit

#: how close the compiled FK kernel's transforms are to the numpy path's (not bit for bit:
#: see mocapd.animation.kinematics._affine_update_kernel)
JIT_ATOL = 1e-12


@pytest.fixture(params=["numpy", "jit"])
def fk_path(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Which path a :class:`KinematicState` built in the test runs: "numpy"
    (``MOCAPD_JIT=0``) or "jit" (the compiled kernel; skipped where numba is missing)."""
    if request.param == "numpy":
        monkeypatch.setenv(jit.ENV, "0")
    else:
        monkeypatch.delenv(jit.ENV, raising=False)
        if not jit.enabled():
            pytest.skip("numba is not importable")
    return request.param


@pytest.fixture
def same_fk(fk_path: str) -> Callable[..., None]:
    """``same_fk(got, want, what="")``: FK results of the path under test against the
    numpy routines or a frozen copy: to the bit on the numpy path, to ``JIT_ATOL`` on
    the kernel's."""

    def check(got: np.ndarray, want: np.ndarray, what: str = "") -> None:
        got, want = np.asarray(got), np.asarray(want)
        assert got.dtype == want.dtype and got.shape == want.shape, what
        if fk_path == "numpy":
            assert got.tobytes() == want.tobytes(), what
        else:
            np.testing.assert_allclose(got, want, rtol=0, atol=JIT_ATOL, err_msg=what)

    return check
