"""The compiled agent frame (``mocapd.animation.agent._frame_kernel``) gives what the
numpy path gives, to the bit.

With JIT on, a one-level frame's Equation 1 (the weighted sum with the held DOF), the
remainder's update, the added actions, the limits, the actions' view and the forward
kinematics of :meth:`Agent.update` are one compiled call; with ``MOCAPD_JIT=0`` (or an
agent whose ``_finish`` is None) the numpy operations run. Here the two side by side:
the kernel alone on random and edge inputs (-0s, values on and beyond the limits, NaN
values and limits, DOF shared by several actions, a projective GM that leaves the
forward kinematics to the state), and agents on random scripts (priorities, fades,
added actions, NaN frames, failing actions, location modes, a correction, batches).
Everything equal to the bit, the kinematic state's transforms too (the kernel runs the
statements of the FK kernel).
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from support.python_process import run_python
from test_frame_equivalence import _agent, _command, _disturb, _run_commands, _same_bytes
from test_kinematics_jit import _random_gm

from mocapd import jit
from mocapd.animation.agent import Agent, _frame_kernel, update_agents
from mocapd.animation.blending import one_level_values_held
from mocapd.animation.correction import Correction
from mocapd.animation.kinematics import KinematicState
from mocapd.animation.skeleton import Posture
from mocapd.models.humanoid import build_humanoid
from mocapd.numpy_direct import clip

pytestmark = pytest.mark.skipif(importlib.util.find_spec("numba") is None,
                                reason="numba is not installed")


@pytest.fixture(scope="module")
def human():
    return build_humanoid()


@pytest.fixture
def kernel(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.delenv(jit.ENV, raising=False)
    compiled = _frame_kernel.compiled()
    assert compiled is not None
    return compiled


def _numpy_frame(gathered, weights, cols, held, added, added_start, lower, upper, gm):
    """What the agent's numpy path does: (DOF, held, gm copy)."""
    n = held.shape[0]
    base = one_level_values_held(weights, cols, gathered, n)
    held = held.copy()
    np.copyto(held, base, where=weights[cols.shape[0] - n:] == 0.0)
    out = base.copy()
    at = added_start
    for dof, effective in added:
        out[dof] += effective * gathered[at:at + len(dof)]
        at += len(dof)
    clip(out, lower, upper, out=out)
    return out, held, gm.copy()


def test_the_kernel_is_the_numpy_frame_to_the_bit(human, kernel) -> None:
    rng = np.random.default_rng(20261224)
    n = human.n_dof
    lo, hi = human.dof_limits.T
    fk = KinematicState(human)
    assert fk._kernel is not None
    reference_fk = KinematicState(human)
    plan = fk._plan
    for case in range(400):
        # blended entries: DOF shared by up to four actions, then the held DOF
        cols = np.concatenate([rng.choice(n, size=int(rng.integers(1, n)), replace=False)
                               for _ in range(int(rng.integers(1, 5)))] + [np.arange(n)]
                              ).astype(np.intp)
        m = len(cols)
        weights = np.where(rng.uniform(size=m) < 0.3, 0.0, rng.uniform(0, 1, m))
        weights[rng.uniform(size=m) < 0.1] = 1.0
        gathered = rng.normal(size=m + 16 + 40) * 10.0 ** rng.integers(-3, 2, m + 56)
        gathered[rng.uniform(size=len(gathered)) < 0.05] = -0.0
        if case % 7 == 3:  # NaN values (the agent never gives the kernel those)
            gathered[rng.integers(m)] = np.nan
        added = []
        for _ in range(int(rng.integers(0, 3))):
            size = int(rng.integers(1, 20))
            added.append((rng.choice(n, size=size, replace=False).astype(np.intp),
                          rng.uniform(0, 1, size)))
        added_dof = (np.concatenate([d for d, _ in added]) if added
                     else np.zeros(0, dtype=np.intp))
        added_weights = np.concatenate([w for _, w in added]) if added else np.zeros(0)
        limits = np.array([lo, hi])
        if case % 5 == 1:  # limits the values sit on, -0 limits, NaN limits
            limits[:, rng.integers(n, size=5)] = gathered[:5]
            limits[0, rng.integers(n, size=3)] = -0.0
            limits[1, rng.integers(n, size=3)] = 0.0
            limits[int(rng.integers(2)), int(rng.integers(n))] = np.nan
        gm = _random_gm(rng)
        if case % 11 == 5:
            gm[3] = (0.01, 0.0, 0.0, 1.0)  # projective: no FK in the kernel
        gm_view = gm if case % 2 else gm.T  # any layout
        held = rng.normal(size=n)
        want, want_held, want_gm = _numpy_frame(gathered, weights, cols, held,
                                                added, m + 16, limits[0], limits[1],
                                                gm_view)
        out, gm_out, view = np.empty(n), np.empty((4, 4)), np.full(n + 16, 7.0)
        write_view = case % 3 != 0
        with_fk = case % 4 != 2
        fk_args = ((plan.affine_index, fk._gm_node, fk._parents, fk._rows, fk._work[0])
                   if with_fk else (np.zeros(0, dtype=np.intp), 0, np.zeros(0, dtype=np.intp),
                                    np.zeros((0, 0, 0)), np.zeros((0, 0, 0))))
        did = kernel(gathered, weights, cols, held, added_dof, added_weights, m + 16,
                     limits, out, view, write_view, gm_view, gm_out, *fk_args)
        _same_bytes(out, want, f"dof {case}")
        _same_bytes(held, want_held, f"held {case}")
        _same_bytes(gm_out, want_gm, f"gm {case}")
        if write_view:
            _same_bytes(view, np.concatenate((want, want_gm.reshape(16))), f"view {case}")
        else:
            assert (view == 7.0).all(), case
        affine = bool((want_gm[3] == (0.0, 0.0, 0.0, 1.0)).all())
        assert did == (with_fk and affine), case
        if did:
            fk._take_posture(out, gm_out)
            reference_fk.update(want, want_gm)
            _same_bytes(fk.global_, reference_fk.global_, f"globals {case}")
            _same_bytes(fk.local, reference_fk.local, f"locals {case}")
            _same_bytes(fk.joint_positions(), reference_fk.joint_positions(), f"joints {case}")
            assert fk.dof is out and fk.gm is gm_out


class _Lean(Correction):
    """Leans every DOF a little (a correction: the frame kernel leaves the view and
    the forward kinematics to the agent)."""

    def apply(self, agent, posture):
        return Posture(posture.dof * 0.99 + 0.001, posture.gm)


def _pair(human, corrected: bool):
    compiled, numpy_path = _agent(Agent, human, "a"), _agent(Agent, human, "b")
    assert compiled._finish is not None and compiled._fk[0].size
    numpy_path._finish = None
    if corrected:
        for agent in (compiled, numpy_path):
            agent.corrections.append(_Lean())
    return compiled, numpy_path


def _same_agents(a, b, pa, pb, frame) -> None:
    _same_bytes(pa.dof, pb.dof, f"dof {frame}")
    _same_bytes(pa.gm, pb.gm, f"gm {frame}")
    _same_bytes(a._held_dof, b._held_dof, f"held {frame}")
    _same_bytes(a._held_gm, b._held_gm, f"held gm {frame}")
    _same_bytes(a.view.dof, b.view.dof, f"view {frame}")
    _same_bytes(a.view.gm, b.view.gm, f"view gm {frame}")
    assert a.effective_weights() == b.effective_weights(), frame
    assert a.describe()["actions"] == b.describe()["actions"], frame
    _same_bytes(a.kinematics.global_, b.kinematics.global_, f"globals {frame}")
    _same_bytes(a.kinematics.dof, b.kinematics.dof, f"state dof {frame}")


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("corrected", [False, True])
def test_agents_with_and_without_the_kernel_give_the_same_frames(human, kernel, seed,
                                                                  corrected) -> None:
    rng = np.random.default_rng(100 + seed)
    compiled, numpy_path = _pair(human, corrected)
    agents = (compiled, numpy_path)
    _run_commands(agents, [("start", "body", {"duration": 0.0})])
    ran = 0
    for frame in range(260):
        t = frame / 64.0
        if rng.uniform() < 0.15:
            _run_commands(agents, [_command(rng) for _ in range(int(rng.integers(1, 3)))])
        _disturb(agents, rng, frame)
        pa, pb = compiled.update(t), numpy_path.update(t)
        ran += compiled._fk_done
        assert not numpy_path._fk_done
        _same_agents(compiled, numpy_path, pa, pb, frame)
    assert compiled.faults.snapshot() == numpy_path.faults.snapshot()
    assert (ran == 0) == corrected  # the kernel's FK ran, but never with a correction


@pytest.mark.parametrize("count", [4, 10])
def test_batches_with_and_without_the_kernel_give_the_same_frames(human, kernel,
                                                                   count) -> None:
    """update_agents: an agent whose kernel runs its FK is left out of the batch (the
    last agent has a correction: always in it), the others batched as before."""
    rng = np.random.default_rng(5)
    pairs = [_pair(human, i == count - 1) for i in range(count)]
    compiled = [a for a, _ in pairs]
    numpy_path = [b for _, b in pairs]
    everyone = compiled + numpy_path
    _run_commands(everyone, [("start", "body", {"duration": 0.0})])
    ran = 0
    for frame in range(150):
        t = frame / 64.0
        if rng.uniform() < 0.2:
            _run_commands(everyone, [_command(rng)])
        _disturb(everyone, rng, frame)
        got, want = update_agents(compiled, t), update_agents(numpy_path, t)
        ran += compiled[0]._fk_done
        assert not compiled[-1]._fk_done
        for a, b, pa, pb in zip(compiled, numpy_path, got, want, strict=True):
            assert not b._fk_done
            _same_agents(a, b, pa, pb, frame)
    assert ran


_PROBE = """
import sys
from mocapd.animation.agent import Agent
from mocapd.models.humanoid import build_humanoid
agent = Agent("a", build_humanoid())
agent.create_action("oscillate", "arm", parts=["L_U_ARM"], amplitude=0.4)
agent.start("arm", duration=0.0)
agent.update(0.0)
print(agent._finish is None, agent._fk_done, "numba" in sys.modules)
"""


def test_with_the_switch_off_the_agent_runs_numpy_and_never_imports_numba() -> None:
    assert run_python(_PROBE, **{jit.ENV: "0"}) == "True False False"
    assert run_python(_PROBE) == "False True True"
