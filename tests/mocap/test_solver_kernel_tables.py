"""The compiled solve's set-up tables (``solver._kernel_tables``): one int and one float
array per solver, the kernel's views of them at the offsets their header gives are the
arrays they were made of, and the fast check's reaches the numpy path sets in place are
the float table's last rows (so the kernel reads what ``_set_check_reach`` wrote)."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from mocapd import jit
from mocapd.mocap import solver as solver_module
from mocapd.mocap.placement import load_profile
from mocapd.mocap.solver import OrientationSolver

pytestmark = pytest.mark.skipif(importlib.util.find_spec("numba") is None,
                                reason="numba is not installed")

SEGMENTS = load_profile("default-12").segments
SPINE = ["pelvis", "thorax", "head", "l_upper_arm"]
SHARES = {"lumbar_lower": 1.0, "lumbar_upper": 1.0, "thoracic_lower": 1.0,
          "thoracic_upper": 0.0}


def _views(ints: np.ndarray, floats: np.ndarray, n: int) -> dict[str, np.ndarray]:
    """The tables cut as _solve_kernel cuts them."""
    q, t2, slots, gm_index = (int(v) for v in ints[1:5])
    off = int(ints[0])
    out: dict[str, np.ndarray] = {"gm_index": np.array(gm_index)}
    for name, size, shape in (("pairs", 2 * n, (2 * n,)), ("neighbours", 2 * t2, (2, t2)),
                              ("entries_take", 5 * n, (n, 5)), ("take", slots, (slots,))):
        out[name] = ints[off:off + size].reshape(shape)
        off += size
    off = 0
    for name, size, shape in (("log_own", 70 * q, (q, 7, 10)),
                              ("split_coef", 243 * q, (q, 27, 9)),
                              ("entries_sign", 5 * n, (n, 5)),
                              ("consts", solver_module._K_WIDTH * n,
                               (n, solver_module._K_WIDTH)),
                              ("weights", 60, (20, 3)), ("reach", 5 * n, (n, 5))):
        out[name] = floats[off:off + size].reshape(shape)
        off += size
    assert off == len(floats)
    return out


@pytest.mark.parametrize("kind", ["default", "spine", "no location"])
def test_the_tables_hold_the_solvers_arrays(skeleton, monkeypatch, kind):
    monkeypatch.delenv(jit.ENV, raising=False)
    if kind == "spine":
        solver = OrientationSolver(skeleton, SPINE, SHARES)
    else:
        solver = OrientationSolver(skeleton, SEGMENTS, location_segment=(
            None if kind == "no location" else "pelvis"))
    assert solver._solve_kernel is not None
    n = solver._n_fit
    views = _views(solver._kernel_ints, solver._kernel_floats, n)
    located = solver.location_index >= 0
    np.testing.assert_array_equal(
        views["pairs"], solver._fit_pairs_loc if located else solver._fit_pairs)
    assert int(views["gm_index"]) == (-1 if located else len(solver.nodes))
    np.testing.assert_array_equal(views["entries_take"], solver._tb_take)
    np.testing.assert_array_equal(views["entries_sign"], solver._tb_sign)
    np.testing.assert_array_equal(views["take"], solver._out_take)
    np.testing.assert_array_equal(views["weights"], solver._cf_weights)
    assert solver._split_plan is not None         # (the multijoint split in place)
    assert views["log_own"].shape[0] > 0 and views["neighbours"].shape[1] > 0
    np.testing.assert_array_equal(views["log_own"], solver._log_own)
    np.testing.assert_array_equal(views["split_coef"], solver._split_coef)
    np.testing.assert_array_equal(views["neighbours"], solver._split_plan[2])
    assert views["consts"][:, solver_module._K_FULL].tolist() == solver._full.tolist()
    # the reaches: set for each lock_resolution in place, in the table
    for lam in (1e-3, 0.02, 0.0):
        solver.lock_resolution = lam
        solver._set_check_reach()
        assert np.shares_memory(solver._check_reach, solver._kernel_floats)
        np.testing.assert_array_equal(views["reach"], solver._check_reach)
        np.testing.assert_array_equal(views["reach"][:, 1:4], solver._fit_reach)
