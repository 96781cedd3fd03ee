"""The solver's compiled solve gives what its numpy path gives: the same decisions, the
values within 1e-12 rad.

With JIT on (``mocapd.jit``) ``OrientationSolver.solve`` runs a frame in one call of
``_solve_kernel``: the targets' matrix products, the multijoint split, the Tait-Bryan
entries and angles, the usual frame's check (under held parents the gimbal-lock
continuity instead), the clamped first branch, the branch choice, the output gather and
the rotation limit's step test (-1: a lock near, an angle within 0.06 degrees of a
middle angle's +-90, a NaN sine with no held parent, a decision within 1e-11 of its
threshold: the numpy path solves the frame); with ``MOCAPD_JIT=0`` it runs the numpy
operations. The kernel sums the products in its own order and takes libm's arc tangents
and sines: two solvers, one of each, run side by side over many random poses (limits,
past limits, gimbal lock, arbitrary orientations, the readings' rounding, held sensors,
free DOF with and without held sensors, NaN readings, steps beyond ``max_step``, a
reset, ``lock_resolution`` changed at run time, a moving performer with sensors lost)
must give the values and last-frame angles within 1e-12, the same branches, refusals
and run state, and take the same path (the benchmark's probe). A process with
``MOCAPD_JIT=0`` runs the numpy path and never imports numba.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import solver_poses
from support.python_process import run_python

from mocapd import jit
from mocapd.animation.kinematics import forward_kinematics
from mocapd.mocap import solver as solver_module
from mocapd.mocap.placement import load_profile
from mocapd.mocap.solver import OrientationSolver

pytestmark = pytest.mark.skipif(importlib.util.find_spec("numba") is None,
                                reason="numba is not installed")

SEGMENTS = load_profile("default-12").segments
#: a spine of three joints (two sharing, a residual taker), a neck of three, an arm
SHARES = {"lumbar_lower": 1.0, "lumbar_upper": 1.0, "thoracic_lower": 1.0,
          "thoracic_upper": 0.0}
SPINE = ["pelvis", "thorax", "head", "l_upper_arm"]
#: what _counting counts
ANSWERS = (0, 1, 2, 3, -1, "over", "free", "held", "held -1")
#: the kernel's values against the numpy path's
ATOL = 1e-12


def _solvers(monkeypatch: pytest.MonkeyPatch, *args, **kw
             ) -> tuple[OrientationSolver, OrientationSolver]:
    """(kernel solver, numpy solver) of the same arguments."""
    monkeypatch.delenv(jit.ENV, raising=False)
    compiled = OrientationSolver(*args, **kw)
    monkeypatch.setenv(jit.ENV, "0")
    numpy_path = OrientationSolver(*args, **kw)
    monkeypatch.delenv(jit.ENV)
    assert compiled._solve_kernel is not None
    assert numpy_path._solve_kernel is None
    return compiled, numpy_path


def _counting(solver: OrientationSolver) -> dict[int, int]:
    """Count the kernel's answers (0 usual, 1 clamped, 2 branch choice, 3 the first
    branch under held parents, -1 to the numpy path; "over": a step beyond the limit,
    "free": slots free; "held": under held parents, "held -1": and to the numpy path)."""
    kernel = solver._solve_kernel
    answers = dict.fromkeys(ANSWERS, 0)

    def counted(*args):
        done = kernel(*args)
        answers[done & 3 if done >= 0 else -1] += 1
        answers["over"] += done >= 4
        flags = args[-1]
        held = bool(flags & solver_module._KF_HELD)
        answers["free"] += done >= 4 and bool(flags & solver_module._KF_FREE)
        answers["held"] += held
        answers["held -1"] += held and done < 0
        return done

    solver._solve_kernel = counted
    return answers


def _path(solver: OrientationSolver) -> str:
    """The benchmark's probe of the last solve's path."""
    if solver._previous_alt is solver._cf_alt:
        return "clamped"
    if any(solver._previous is v for v in solver._chosen_views):
        return "usual"
    return "general"


def _same(compiled: OrientationSolver, numpy_path: OrientationSolver, got: np.ndarray,
          want: np.ndarray, where: str) -> None:
    np.testing.assert_allclose(got, want, rtol=0.0, atol=ATOL, equal_nan=True,
                               err_msg=where)
    np.testing.assert_allclose(compiled._previous, numpy_path._previous, rtol=0.0,
                               atol=ATOL, equal_nan=True, err_msg=where)
    np.testing.assert_array_equal(compiled._previous_alt, numpy_path._previous_alt,
                                  err_msg=where)
    np.testing.assert_array_equal(compiled.refused_now, numpy_path.refused_now,
                                  err_msg=where)
    np.testing.assert_array_equal(compiled._run, numpy_path._run, err_msg=where)
    assert compiled.refused == numpy_path.refused, where
    assert compiled.holding == numpy_path.holding, where
    assert _path(compiled) == _path(numpy_path), where


def _frames(skeleton, nodes, rng, n, rounding: bool):
    return solver_poses.frames(
        skeleton, nodes, rng, n,
        cycle=("random", "step", "step", "on_limit", "past_limit", "same", "step",
               "arbitrary"),
        step=0.02, lock_at=(5, 6), lock_exponents=(-9, -0.3), exact_lock_every=11,
        rounding_every=3 if rounding else None)


@pytest.mark.parametrize("location", ["pelvis", None])
@pytest.mark.parametrize("max_step", [np.radians(45.0), np.radians(5.0), None])
def test_the_kernels_solve_as_the_numpy_path(skeleton, monkeypatch, location, max_step):
    answers_total = dict.fromkeys(ANSWERS, 0)
    refused = 0
    for seed in range(3):
        rng = np.random.default_rng(100 * seed + 7)
        kw = dict(location_segment=location, max_step=max_step)
        compiled, numpy_path = _solvers(monkeypatch, skeleton, SEGMENTS, **kw)
        answers = _counting(compiled)
        frames = _frames(skeleton, compiled.nodes, rng, 500, rounding=seed != 1)
        scope = len(compiled.scope_dof)
        out = np.empty(scope)
        strided = np.empty(2 * scope)[::2]
        row = np.empty((1, scope))
        for k, rot, gm_rot, free, held in solver_poses.inputs(
                frames, rng, scope, held_every=13, nan_every=37):
            if held is None and k % 7 == 2:    # slots free with no sensor held
                free = rng.random(scope) < 0.3
            if k == 250:                       # parameters changed at run time
                compiled.lock_resolution = numpy_path.lock_resolution = 0.02
            if k == 380:
                compiled.lock_resolution = numpy_path.lock_resolution = 0.0
            if k == 300:                       # a new start
                compiled.reset()
                numpy_path.reset()
            if k % 5 == 0:                     # into a caller's array (the kernel's)
                got = compiled.solve(rot, gm_rot, free, held, out=out).copy()
            elif k % 5 == 1:                   # a strided one (the kernel's too)
                got = compiled.solve(rot, gm_rot, free, held, out=strided).copy()
            elif k % 5 == 2:                   # one of another shape: copied into
                got = compiled.solve(rot, gm_rot, free, held, out=row)[0].copy()
            else:
                got = compiled.solve(rot, gm_rot, free, held)
            want = numpy_path.solve(rot, gm_rot, free, held)
            _same(compiled, numpy_path, got, want, f"seed {seed} frame {k}")
            # the same input again (the loop faster than the device)
            got = compiled.solve(rot, gm_rot, free, held)
            want = numpy_path.solve(rot, gm_rot, free, held)
            _same(compiled, numpy_path, got, want, f"seed {seed} frame {k} again")
        refused += compiled.refused
        for key, count in answers.items():
            answers_total[key] += count
    # every answer of the kernel given often
    assert min(answers_total[path] for path in (0, 1, 2, -1)) > 50, answers_total
    assert answers_total[3] > 10 and answers_total["held"] > 150, answers_total
    assert answers_total["held -1"] > 5, answers_total
    if max_step is not None:
        assert refused > 20 and answers_total["over"] > 20, answers_total
        assert answers_total["free"] > 5, answers_total


def test_the_kernels_solve_a_spine_of_three_sharing_joints(skeleton, monkeypatch):
    rng = np.random.default_rng(5)
    compiled, numpy_path = _solvers(monkeypatch, skeleton, SPINE, SHARES,
                                    max_step=np.radians(45.0))
    # the spine's and the neck's groups: three joints each, two sharing, one taker
    assert len(compiled._multi) == 6 and len(compiled._takers) == 2
    answers = _counting(compiled)
    frames = _frames(skeleton, compiled.nodes, rng, 400, rounding=True)
    for k, rot, gm_rot, free, held in solver_poses.inputs(
            frames, rng, len(compiled.scope_dof), held_every=17, nan_every=41):
        got = compiled.solve(rot, gm_rot, free, held)
        want = numpy_path.solve(rot, gm_rot, free, held)
        _same(compiled, numpy_path, got, want, f"frame {k}")
    assert answers[0] > 20 and answers[2] > 20, answers


def test_the_kernels_follow_a_moving_performer(skeleton, monkeypatch):
    """Small steps through shoulder abductions past 90 degrees and back (the other
    branch wins, ties at the limits) and near the shoulders' lock, with the readings'
    rounding, now and then with a sensor lost (its last orientation held, its joints
    free): every path in turn."""
    rng = np.random.default_rng(11)
    compiled, numpy_path = _solvers(monkeypatch, skeleton, SEGMENTS,
                                    max_step=np.radians(45.0))
    answers = _counting(compiled)
    abduction = [skeleton.dof_index(f"{side}_shoulder_abduction") for side in "lr"]
    flexion = [skeleton.dof_index(f"{side}_elbow_flexion") for side in "lr"]
    lim = skeleton.dof_limits
    lost_at = {100: "l_forearm", 300: "thorax", 500: "l_upper_arm"}
    held = None
    for k in range(700):
        dof = skeleton.rest_dof.copy()
        dof[abduction] = np.pi / 2 + 1.2 * np.sin(k / 40.0 + np.array([0.0, 1.0]))
        dof[flexion] = np.clip(lim[flexion, 1] * (0.5 + 0.6 * np.sin(k / 25.0)),
                               lim[flexion, 0], lim[flexion, 1])
        rot = forward_kinematics(skeleton, dof, skeleton.rest_gm)[compiled.nodes, :3, :3]
        rot = rot @ solver_poses.turns(rng, len(rot), (-5.0, -3.0), log=True)
        if k % 100 == 0:
            held = None
            if k in lost_at:
                held = np.zeros(len(rot), dtype=bool)
                held[SEGMENTS.index(lost_at[k])] = True
                kept = rot[held].copy()
        free = None
        if held is not None:
            rot[held] = kept
            free = compiled.touch[held][0]
        got = compiled.solve(rot, None, free, held)
        want = numpy_path.solve(rot, None, free, held)
        _same(compiled, numpy_path, got, want, f"frame {k}")
    assert min(answers[0], answers[1], answers[2]) > 20 and answers[-1] > 0, answers
    assert answers["held"] >= 100, answers


def test_a_solve_builds_no_kernel(skeleton, monkeypatch):
    compiled, _ = _solvers(monkeypatch, skeleton, SEGMENTS)

    def refuse():
        raise AssertionError("a solve built a kernel")

    monkeypatch.setattr(solver_module._solve_kernel, "compiled", refuse)
    answers = _counting(compiled)
    rng = np.random.default_rng(3)
    for rot, gm_rot in _frames(skeleton, compiled.nodes, rng, 40, rounding=True):
        compiled.solve(rot, gm_rot)
    assert answers[0] + answers[1] + answers[2] > 20, answers


_PROBE = """
import sys
import numpy as np
from mocapd.animation.kinematics import forward_kinematics
from mocapd.mocap.placement import load_profile
from mocapd.mocap.solver import OrientationSolver
from mocapd.models.humanoid import build_humanoid
skeleton = build_humanoid()
solver = OrientationSolver(skeleton, load_profile("default-12").segments)
rot = forward_kinematics(skeleton, skeleton.rest_dof, skeleton.rest_gm)[solver.nodes, :3, :3]
values = solver.solve(rot)
print(solver._solve_kernel is not None,
      bool(np.allclose(values, solver.rest_values, atol=1e-9)), "numba" in sys.modules)
"""


def test_a_process_with_the_switch_off_runs_the_numpy_path_without_numba():
    assert run_python(_PROBE, **{jit.ENV: "0"}) == "False True False"


def test_a_process_with_the_switch_on_runs_the_kernel():
    assert run_python(_PROBE) == "True True True"
