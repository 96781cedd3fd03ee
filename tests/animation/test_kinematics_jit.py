"""The compiled per-frame FK (``mocapd.jit``) gives what the numpy path gives, to 1e-12.

:class:`KinematicState`'s single-posture affine path runs one numba kernel when JIT is on
(``_affine_update_kernel``) and its numpy formulation with ``MOCAPD_JIT=0``: every reader
of the state (globals, locals, joint positions, one node's global, the inverses) agrees
between the two over many random postures and GM matrices, on the humanoid and on object
skeletons, with -0s, large angles and NaN or infinite DOF among them. The switch is read
where a state is built; a process with ``MOCAPD_JIT=0`` never imports numba, and
``import mocapd`` does not import it either.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from conftest import JIT_ATOL
from support.python_process import run_python

from mocapd import jit
from mocapd.animation.kinematics import (
    KinematicState,
    _affine_update_kernel,
    fk_plan,
    forward_kinematics,
    local_transforms,
)
from mocapd.animation.skeleton import Skeleton
from mocapd.models.humanoid import build_humanoid
from mocapd.models.objects import load_object
from mocapd.rotations import quat_to_matrix

pytestmark = pytest.mark.skipif(importlib.util.find_spec("numba") is None,
                                reason="numba is not installed")


def _states(skeleton: Skeleton, monkeypatch: pytest.MonkeyPatch
            ) -> tuple[KinematicState, KinematicState]:
    """(kernel state, numpy state) of ``skeleton``."""
    monkeypatch.delenv(jit.ENV, raising=False)
    compiled = KinematicState(skeleton)
    monkeypatch.setenv(jit.ENV, "0")
    numpy_path = KinematicState(skeleton)
    monkeypatch.delenv(jit.ENV)
    assert compiled._kernel is not None
    assert numpy_path._kernel is None
    return compiled, numpy_path


def _random_gm(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    gm = np.eye(4)
    gm[:3, :3] = quat_to_matrix(q / np.linalg.norm(q))
    gm[:3, 3] = rng.normal(scale=2.0, size=3)
    return gm


def _random_dof(skeleton: Skeleton, rng: np.random.Generator, frame: int) -> np.ndarray:
    lo, hi = skeleton.dof_limits.T
    dof = rng.uniform(lo, hi)
    if frame % 4 == 1:
        dof = rng.uniform(-40.0, 40.0, skeleton.n_dof)  # far outside the limits
    if frame % 6 == 2:
        dof[rng.uniform(size=dof.size) < 0.2] = -0.0
    if frame % 10 == 7 and dof.size:
        dof[int(rng.integers(dof.size))] = rng.choice([np.nan, np.inf, -np.inf])
    return dof


def _close(got: np.ndarray, want: np.ndarray, what: str) -> None:
    """To JIT_ATOL, NaN where the numpy path has NaN."""
    assert got.shape == want.shape and got.dtype == want.dtype, what
    np.testing.assert_allclose(got, want, rtol=0, atol=JIT_ATOL, err_msg=what)


def _every_reader_close(compiled: KinematicState, numpy_path: KinematicState,
                        rng: np.random.Generator, what: str) -> None:
    n = compiled.skeleton.n_nodes
    # the readers that work straight from the rows, before the square arrays exist
    _close(compiled.joint_positions(), numpy_path.joint_positions(), f"joints {what}")
    for node in (0, int(rng.integers(n)), n - 1, -1):
        _close(compiled.node_global(node), numpy_path.node_global(node), f"node {node} {what}")
    _close(compiled.global_, numpy_path.global_, f"globals {what}")
    _close(compiled.local, numpy_path.local, f"locals {what}")
    _close(compiled.joint_positions(), numpy_path.joint_positions(), f"joints after {what}")
    name = compiled.skeleton.node_names[int(rng.integers(n))]
    _close(compiled.node_global(name), numpy_path.node_global(name), f"{name} {what}")
    _close(compiled.node_local(name), numpy_path.node_local(name), f"local {name} {what}")
    if np.isfinite(numpy_path.global_).all():
        _close(compiled.global_inverse, numpy_path.global_inverse, f"global inverse {what}")
        _close(compiled.local_inverse, numpy_path.local_inverse, f"local inverse {what}")
    np.testing.assert_array_equal(compiled.dof, numpy_path.dof)
    np.testing.assert_array_equal(compiled.gm, numpy_path.gm)


@pytest.mark.parametrize("name", ["humanoid", "balloon", "box"])
def test_the_kernel_gives_the_numpy_path(name, monkeypatch) -> None:
    skeleton = build_humanoid() if name == "humanoid" else load_object(name)
    compiled, numpy_path = _states(skeleton, monkeypatch)
    _every_reader_close(compiled, numpy_path, np.random.default_rng(0), "rest")
    rng = np.random.default_rng(len(name))
    for frame in range(300):
        dof = _random_dof(skeleton, rng, frame)
        gm = _random_gm(rng)
        if frame % 9 == 4:  # a projective GM: the general path on both, then back
            gm[3] = (0.01, 0.0, 0.0, 1.0)
        copy = frame % 3 != 0
        with np.errstate(invalid="ignore"):  # the sine of an infinite DOF
            compiled.update(dof.copy(), gm.copy(), copy=copy)
            numpy_path.update(dof.copy(), gm.copy(), copy=copy)
        _every_reader_close(compiled, numpy_path, rng, f"{name} frame {frame}")
        if frame % 9 != 4 and np.isfinite(dof).all():
            _close(compiled.global_, forward_kinematics(skeleton, dof, gm), f"fk {frame}")


def test_what_one_frame_handed_out_stays_that_frames(monkeypatch) -> None:
    """The joint positions and node globals read from the rows are copies."""
    human = build_humanoid()
    compiled, numpy_path = _states(human, monkeypatch)
    rng = np.random.default_rng(5)
    kept = []
    for _ in range(6):
        dof, gm = _random_dof(human, rng, 0), _random_gm(rng)
        compiled.update(dof, gm)
        numpy_path.update(dof, gm)
        kept.append((compiled.joint_positions(), compiled.node_global(7),
                     numpy_path.joint_positions(), numpy_path.node_global(7)))
    for frame, (joints, node, want_joints, want_node) in enumerate(kept):
        _close(joints, want_joints, str(frame))
        _close(node, want_node, str(frame))


def test_the_kernel_on_a_tree_with_two_roots(monkeypatch) -> None:
    """A node without a parent after the first: its global is its local, its children
    compose on it (the kernel called directly, against products written out)."""
    monkeypatch.delenv(jit.ENV, raising=False)
    human = build_humanoid()
    plan = fk_plan(human)
    kernel = _affine_update_kernel.compiled()
    parents = human.parents.astype(np.intp)
    parents[40] = -1
    rng = np.random.default_rng(9)
    for _ in range(10):
        dof, gm = _random_dof(human, rng, 0), _random_gm(rng)
        rows, out = plan.affine_offsets.copy(), plan.affine_offsets.copy()
        kernel(dof, gm, plan.affine_index, int(plan.gm_node), parents, rows, out)
        local = local_transforms(human, dof, gm)
        _close(rows[:, :, : human.n_nodes].transpose(2, 0, 1), local, "locals")
        want = np.empty_like(local)
        for i, p in enumerate(parents):
            want[i] = local[i] if p < 0 else want[p] @ local[i]
        _close(np.ascontiguousarray(out[:, :, : human.n_nodes].transpose(2, 0, 1)), want,
               "globals")
        np.testing.assert_array_equal(out[:, :, -1], np.eye(4))  # the sentinel untouched


def test_the_switch_is_read_where_a_state_is_built(monkeypatch) -> None:
    human = build_humanoid()
    monkeypatch.setenv(jit.ENV, "0")
    assert not jit.enabled()
    assert KinematicState(human)._kernel is None
    monkeypatch.setenv(jit.ENV, "1")
    assert jit.enabled()
    assert KinematicState(human)._kernel is not None
    # no affine layout (an object without DOF): the numpy path whatever the switch
    assert KinematicState(load_object("horizontal_bar"))._kernel is None


_PROBE = """
import sys
import mocapd, mocapd.jit, mocapd.animation.kinematics as k, mocapd.animation.agent
from mocapd.models.humanoid import build_humanoid
before = "numba" in sys.modules
state = k.KinematicState(build_humanoid())
print(before, state._kernel is not None, "numba" in sys.modules, mocapd.jit.enabled())
"""


def test_a_process_with_the_switch_off_runs_numpy_and_never_imports_numba() -> None:
    assert run_python(_PROBE, **{jit.ENV: "0"}) == "False False False False"


def test_numba_is_imported_by_the_first_kernel_not_by_import_mocapd() -> None:
    assert run_python(_PROBE) == "False True True True"


def test_a_kernel_without_a_cache_place_is_compiled_uncached(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """numba refuses ``cache=True`` where it finds no writable cache place (here: no
    locator of a cache place at all): the kernel is built without the cache instead of
    failing."""
    numba = pytest.importorskip("numba")
    caching = importlib.import_module("numba.core.caching")
    impl = getattr(caching, "CacheImpl", None) or caching._CacheImpl  # (renamed in 0.6x)
    monkeypatch.setattr(impl, "_locator_classes", [])

    def twice(x):
        return 2 * x

    kernel = jit.njit("float64(float64)")(twice)
    built = kernel._build(numba)
    assert built(2.0) == 4.0
    assert isinstance(built._cache, caching.NullCache)
