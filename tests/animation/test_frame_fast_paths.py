"""The per-frame fast paths of the animation core give what the general routines give.

- ``KinematicState.update`` on float64 arrays with an affine GM takes a preallocated
  path (the locals kept between frames, the global transforms squared on first read):
  equal to ``forward_kinematics`` and to the node-by-node definition, also after a
  non-affine GM, and what it handed out for one frame is not changed by the next.
- ``Agent.update`` (one finiteness test of everything a frame gathers, the last good
  values kept as views of it, Equation 1 as one weighted sum with the held DOF, the
  weights and effective weights kept while no trajectory moves): the postures,
  effective weights and fault counts of the frame as it was before, to the bit, over
  starts, takeovers, fades, added actions, NaN frames, failing actions and location
  modes.
"""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.animation.action import ADDED, BLENDED, SpecialisedAction
from mocapd.animation.agent import Agent
from mocapd.animation.blending import (
    blend_values,
    mix_weights,
    one_level_values,
    one_level_values_held,
    one_level_weights,
)
from mocapd.animation.gm_blending import blend_gm
from mocapd.animation.kinematics import (
    KinematicState,
    forward_kinematics,
    local_transforms,
    update_states,
)
from mocapd.animation.skeleton import Posture
from mocapd.animation.weights import WeightTrajectory
from mocapd.models.humanoid import build_humanoid
from mocapd.rotations import quat_to_matrix

RNG = np.random.default_rng(20261223)


@pytest.fixture(scope="module")
def human():
    return build_humanoid()


def _random_gm() -> np.ndarray:
    q = RNG.normal(size=4)
    gm = np.eye(4)
    gm[:3, :3] = quat_to_matrix(q / np.linalg.norm(q))
    gm[:3, 3] = RNG.normal(size=3)
    return gm


def _reference_globals(skel, dof: np.ndarray, gm: np.ndarray) -> np.ndarray:
    """Parents before children, one product per node, from the local transforms."""
    local = local_transforms(skel, dof, gm)
    g = np.empty_like(local)
    for i in range(skel.n_nodes):
        p = skel.parents[i]
        g[i] = local[i] if p < 0 else g[p] @ local[i]
    return g


def test_kinematic_state_fast_update_equals_the_general_routines(human, fk_path,
                                                                 same_fk) -> None:
    """The numpy path to the bit, the compiled kernel to 1e-12 (``same_fk``)."""
    lo, hi = human.dof_limits.T
    state = KinematicState(human)
    assert (state._kernel is not None) == (fk_path == "jit")
    kept = []
    for frame in range(12):
        dof = RNG.uniform(lo, hi)
        gm = _random_gm()
        if frame == 5:  # a projective GM: the general path, then back to the fast one
            gm[3] = (0.01, 0.0, 0.0, 1.0)
        # as lists on odd frames: through the input checks, the same result
        state.update(dof.tolist() if frame % 2 else dof, gm.tolist() if frame % 2 else gm)
        want = forward_kinematics(human, dof, gm)
        np.testing.assert_allclose(want, _reference_globals(human, dof, gm), rtol=0,
                                   atol=1e-12)
        positions = state.joint_positions()  # read before the square array exists
        index = int(RNG.integers(human.n_nodes))
        same_fk(state.node_global(index), want[index])
        same_fk(positions, want[:, :3, 3])
        same_fk(state.global_, want)
        same_fk(state.local, local_transforms(human, dof, gm))
        np.testing.assert_array_equal(state.dof, dof)
        np.testing.assert_array_equal(state.gm, gm)
        kept.append((positions, state.global_, state.local, want))
    # what one frame handed out stays that frame's (the arrays are the caller's)
    for positions, global_, _, want in kept:
        same_fk(positions, want[:, :3, 3])
        same_fk(global_, want)
    assert not np.array_equal(kept[0][2], kept[1][2])


def test_kinematic_state_node_global_negative_index_is_the_last_node(human) -> None:
    state = KinematicState(human)
    state.update(RNG.uniform(*human.dof_limits.T), _random_gm())
    np.testing.assert_array_equal(state.node_global(-1), state.global_[-1])


# -- the agent's frame ---------------------------------------------------------------------


class _ReferenceAgent(Agent):
    """The agent frame as it was before the fast path (commit 518ac74), with the blend
    layout and its weights rebuilt every frame: each action checks its own output and
    keeps its last good values, the blended values and the locations are gathered and
    tested again, Equation 1 as ``free * held + sum`` (``one_level_values``)."""

    def _frame(self, t: float) -> Posture:
        self._layout = None
        t = self._clock(t)
        blended, added, blended_values, gms = self._ref_contributions(self._ref_execute(t))
        base, base_gm = self._ref_blend(blended, blended_values, gms)
        out = self._ref_add(base, added)
        posture = self._correct(Posture(out, base_gm.copy()))
        self.posture = posture
        self._view_dof[:] = posture.dof
        self._view_gm[:] = posture.gm
        return posture

    def _ref_execute(self, t: float) -> list:
        contributing = []
        for action in self.actions.values():
            if not action.running:
                continue
            try:
                if action.execute(t):
                    contributing.append(action)
            except Exception as exc:
                self.faults.count("action_failed", f"{action.name}: {exc!r}; action stopped")
                action.abort(t)
                if action.running:
                    contributing.append(action)
        return contributing

    def _ref_contributions(self, contributing: list):
        blended = [a for a in contributing if a.mode != ADDED]
        added = [a for a in contributing if a.mode == ADDED]
        for attempt in range(2):
            gm_list = [a.scope.gm for a in blended if a.scope.drives_location]
            pieces = [a.scope.values for a in blended]
            size = sum(len(p) for p in pieces)
            pieces += [g.ravel() for g in gm_list] + [a.scope.values for a in added]
            everything = np.concatenate(pieces) if pieces else np.zeros(0)
            values = everything[:size] if blended else None
            if attempt or np.isfinite(everything).all():
                break
            blended = self._drop_non_finite(blended)
            added = self._drop_non_finite(added)
        movers = [a for a in blended if a.scope.drives_location]
        gms = np.array([a.location.apply(a.scope.gm, self._blend_gm) for a in movers]) \
            if movers else None
        return blended, added, values, gms

    def _ref_blend(self, blended: list, blended_values, gms):
        n = self.skeleton.n_dof
        layout = self._layout_for(blended)
        if blended:
            trajectories = [a.scope.trajectory for a in blended]
            weights = [tr.current for tr in trajectories] + [tr.presence for tr in trajectories]
        if blended and len(layout.levels) == 1:
            half = len(blended)
            flat, free = one_level_weights(np.concatenate(weights[:half]),
                                           np.concatenate(weights[half:]), layout.own_cols, n)
            base = one_level_values(flat[layout.value_pos], layout.value_cols, blended_values,
                                    self._held_dof, free)
            location_weights = flat[layout.location_pos]
        else:
            own, presence, values = layout.own, layout.presence, layout.values
            if blended:
                own[layout.own_rows, layout.own_cols] = np.concatenate(weights[: len(blended)])
                presence[layout.own_rows, layout.own_cols] = np.concatenate(
                    weights[len(blended):])
                values[layout.value_rows, layout.value_cols] = blended_values
            effective, free = mix_weights(own, presence, layout.priority, layout.levels)
            base = blend_values(self._held_dof, values, effective[:, :n], free[:n])
            flat = effective[layout.own_rows, layout.own_cols]
            location_weights = effective[layout.mover_cols, n]
        base_gm = self._held_gm
        if gms is not None:
            base_gm = blend_gm(self._held_gm, gms, location_weights, layout.tracks,
                               renormalise=self.frames % 64 == 0)
        if bool((free[:n] == 0.0).all()):
            self._held_dof = base
        else:
            np.copyto(self._held_dof, base, where=free[:n] == 0.0)
        if free[n] == 0.0:
            self._held_gm = base_gm
        self._blend_gm = base_gm
        for scope, start, end, moves in layout.spans:
            scope.effective[:] = flat[start:end]
            scope.gm_effective = float(flat[end]) if moves else 0.0
        return base, base_gm

    def _ref_add(self, base: np.ndarray, added: list) -> np.ndarray:
        out = base.copy()
        for action in added:
            scope = action.scope
            scope.effective[:] = scope.trajectory.current[: scope.size]
            out[scope.dof] += scope.effective * scope.values
        return np.minimum(np.maximum(out, self._lower, out=out), self._upper, out=out)


class _Glitchy(SpecialisedAction):
    """Head flexion 0.3 sin(t); NaN (or infinity) at the frames listed, raises from
    ``fail_at`` on; ``bad_from_start``: no finite frame before its first NaN."""

    kind = "glitchy"
    modes = (BLENDED, ADDED)

    def __init__(self, name, skeleton, bad=(), fail_at=None, bad_from_start=False):
        self.bad, self.fail_at, self.bad_from_start = set(bad), fail_at, bad_from_start
        self.calls = 0
        super().__init__(name, skeleton)

    def build_scope(self, skeleton):
        return {"HEAD"}, skeleton.body_parts["HEAD"], False

    def generate(self, t):
        self.calls += 1
        if self.fail_at is not None and self.calls >= self.fail_at:
            raise RuntimeError("generator bug")
        bad = self.calls in self.bad or (self.bad_from_start and self.calls < 4)
        self.scope.values[:] = (np.inf if self.calls % 2 else np.nan) if bad else (
            0.3 * np.sin(t) + 0.01 * np.arange(self.scope.size))


class _BadPlace(SpecialisedAction):
    """A location that turns about +Y, NaN at some frames (its DOF stay finite)."""

    kind = "bad-place"

    def __init__(self, name, skeleton, bad=()):
        self.bad = set(bad)
        self.calls = 0
        super().__init__(name, skeleton)

    def build_scope(self, skeleton):
        return {"HEAD"}, np.array([skeleton.dof_index("head_rotation")]), True

    def generate(self, t):
        self.calls += 1
        c, s = np.cos(0.7 * t), np.sin(0.7 * t)
        self.scope.gm[:] = [[c, 0, s, 0.1 * t], [0, 1, 0, 0], [-s, 0, c, 0.2], [0, 0, 0, 1]]
        self.scope.gm[0, 0] = np.nan if self.calls in self.bad else c
        self.scope.values[:] = 0.2 * t


def _scripted(cls, human):
    agent = cls("a", human)
    agent.create_action("oscillate", "arm", parts=["L_U_ARM", "L_L_ARM"], amplitude=0.4)
    agent.create_action("oscillate", "arm2", parts=["L_L_ARM"], amplitude=0.2, frequency=0.7)
    agent.create_action("breathing", "breath")
    agent.create_action("nod", "nod", count=0)
    agent.create_action("nod", "nod-added", count=0, amplitude=0.1)
    agent.create_action("spin", "spin", speed=0.5)
    agent.create_action("spin", "spin2", speed=-0.3, axis=(0.0, 0.0, 1.0))
    agent.add_action(_Glitchy("glitch", human, bad={20, 21, 40}))
    agent.add_action(_Glitchy("fresh-nan", human, bad_from_start=True))
    agent.add_action(_Glitchy("fails", human, fail_at=15))
    agent.add_action(_Glitchy("added-nan", human, bad={10}))
    agent.add_action(_Glitchy("added-fresh-nan", human, bad_from_start=True))
    agent.add_action(_BadPlace("place", human, bad={5, 6}))
    return agent


#: frame -> commands (start, stop, modify) with their arguments
_SCRIPT = {
    0: [("start", "arm", {"duration": 0.1}), ("start", "breath", {}),
        ("start", "spin", {"duration": 0.0}), ("start", "nod", {"duration": 0.0})],
    5: [("start", "nod-added", {"mode": "added", "duration": 0.05, "weight": 0.6})],
    10: [("start", "arm2", {"priority": 3, "duration": 0.05})],
    20: [("start", "spin2", {"duration": 0.2, "weight": 0.5, "priority": 2})],
    25: [("start", "glitch", {"priority": 4, "duration": 0.0})],
    30: [("modify", "arm", {"weight": 0.4, "duration": 0.1})],
    35: [("stop", "arm2", {"duration": 0.05}), ("start", "added-nan", {"mode": "added"})],
    45: [("start", "fails", {"priority": 5, "duration": 0.0})],
    50: [("stop", "spin", {"duration": 0.0}), ("stop", "nod", {"duration": 0.0})],
    55: [("start", "place", {"priority": 6, "duration": 0.1, "location": "dynamic"})],
    60: [("start", "added-fresh-nan", {"mode": "added", "weight": 0.5})],
    70: [("start", "fresh-nan", {"priority": 7, "duration": 0.0}),
         ("stop", "glitch", {"duration": 0.1})],
    80: [("start", "spin", {"duration": 0.3, "priority": 8, "location": "offset"})],
    95: [("stop", "place", {"duration": 0.0}),
         ("start", "nod", {"duration": 0.2, "priority": 9})],
    110: [("stop", "breath", {"duration": 0.1}), ("modify", "spin2", {"weight": 1.0})],
}


def test_the_agent_frame_equals_the_reference_frame_to_the_bit(human) -> None:
    """Starts, priority takeovers, partial weights and fades, added actions, NaN and
    infinite frames (with and without a last good frame, in DOF and in a location),
    a generator that raises, location modes: the same postures, effective weights and
    fault counts as the frame before the fast path."""
    fast, reference = _scripted(Agent, human), _scripted(_ReferenceAgent, human)
    for frame in range(140):
        t = frame / 60.0
        for agent in (fast, reference):
            for command, name, kwargs in _SCRIPT.get(frame, []):
                getattr(agent, command)(name, **kwargs)
        a, b = fast.update(t), reference.update(t)
        np.testing.assert_array_equal(a.dof, b.dof, err_msg=f"frame {frame}")
        np.testing.assert_array_equal(a.gm, b.gm, err_msg=f"frame {frame}")
        assert fast.effective_weights() == reference.effective_weights(), frame
        for name in ("arm", "nod", "glitch", "place", "added-fresh-nan", "breath"):
            assert fast.part_weights(name) == reference.part_weights(name), frame
        assert fast.describe() == reference.describe(), frame
    counts = fast.faults.snapshot()
    assert counts == reference.faults.snapshot()
    assert counts["non_finite_values"] >= 5 and counts["action_failed"] == 1
    assert fast.actions["fails"].state.value == "stopped"


def test_equation_1_as_one_weighted_sum_equals_free_held_plus_the_sum() -> None:
    """one_level_values_held against one_level_values, to the bit, with DOF shared by
    up to five actions and free shares strictly between 0 and 1 (where the order of
    the additions shows)."""
    n = 30
    for _ in range(300):
        cols = np.concatenate([RNG.choice(n, size=int(RNG.integers(1, n)), replace=False)
                               for _ in range(int(RNG.integers(1, 6)))]).astype(np.intp)
        weights = RNG.uniform(0, 1, len(cols))
        values = RNG.normal(size=len(cols)) * 10.0 ** RNG.integers(-3, 4, len(cols))
        held = RNG.normal(size=n)
        free = np.where(RNG.uniform(size=n + 1) < 0.3, 0.0, RNG.uniform(0, 1, n + 1))
        want = one_level_values(weights, cols, values, held, free)
        got = one_level_values_held(np.concatenate((weights, free[:n])),
                                    np.concatenate((cols, np.arange(n))),
                                    np.concatenate((values, held, RNG.normal(size=7))), n)
        np.testing.assert_array_equal(got, want)


class _Scaled(WeightTrajectory):
    """Hands out its weights times a factor that changes at some frames, as new arrays
    and without counting them (as the live-mocap availability does)."""

    __slots__ = ("_scaled", "factor")

    def __init__(self, n: int) -> None:
        super().__init__(n)
        self.factor = 1.0
        self._scaled = np.zeros(n)

    def value(self, t: float) -> np.ndarray:
        self._scaled = super().value(t) * self.factor
        return self._scaled

    @property
    def current(self) -> np.ndarray:
        return self._scaled.copy()

    @property
    def presence(self) -> np.ndarray:
        return self._p_out * self.factor


def test_a_trajectory_that_does_not_count_its_changes_is_never_cached(human) -> None:
    agents = []
    for cls in (Agent, _ReferenceAgent):
        agent = cls("a", human)
        for name, part in (("one", "L_L_ARM"), ("two", "L_U_ARM")):  # one level
            action = agent.create_action("oscillate", name, parts=[part], amplitude=0.4)
            action.scope.trajectory = _Scaled(action.scope.size)
            agent.start(name, duration=0.0, weight=0.7)
        agents.append(agent)
    for frame in range(40):
        for agent in agents:
            for name in ("one", "two"):
                agent.actions[name].scope.trajectory.factor = 1.0 - 0.02 * (frame // 7)
        a, b = (agent.update(frame / 60.0) for agent in agents)
        np.testing.assert_array_equal(a.dof, b.dof)
        assert agents[0].effective_weights() == agents[1].effective_weights()
    assert agents[0].effective_weights()["one"] < 1.0


@pytest.mark.parametrize("projective", [False, True])
def test_batch_fk_of_affine_postures_equals_one_posture_at_a_time(human, projective) -> None:
    """The batch levels on the node-major, frames-innermost layout (and, with one
    projective GM in the batch, the general levels) against single postures."""
    lo, hi = human.dof_limits.T
    dofs = RNG.uniform(lo, hi, (12, human.n_dof))
    gms = np.array([_random_gm() for _ in range(12)])
    if projective:
        gms[4, 3] = (0.0, 0.02, 0.0, 1.0)
    batch = forward_kinematics(human, dofs.reshape(3, 4, -1), gms.reshape(3, 4, 4, 4))
    states = [KinematicState(human) for _ in range(12)]
    update_states(states, dofs, gms)
    for i in range(12):
        one = forward_kinematics(human, dofs[i], gms[i])
        np.testing.assert_allclose(batch.reshape(12, *one.shape)[i], one, rtol=0, atol=1e-12)
        np.testing.assert_allclose(states[i].global_, one, rtol=0, atol=1e-12)
        np.testing.assert_allclose(states[i].joint_positions(), one[:, :3, 3], rtol=0,
                                   atol=1e-12)


def test_a_trajectory_replaced_while_running_is_the_one_read(human) -> None:
    """The blend layout keeps the blended actions' trajectories: one replaced while its
    action runs (the same weights, then a modify) is read from the next frame on."""
    agents = []
    for cls in (Agent, _ReferenceAgent):
        agent = cls("a", human)
        for name, part in (("one", "L_L_ARM"), ("two", "L_U_ARM")):
            agent.create_action("oscillate", name, parts=[part], amplitude=0.4)
            agent.start(name, duration=0.0, weight=0.7)
        agents.append(agent)
    for frame in range(30):
        if frame == 10:
            for agent in agents:
                scope = agent.actions["one"].scope
                scope.trajectory = _Scaled(scope.size)
                scope.trajectory.retarget(0.7, 0.0, frame / 60.0)
                scope.trajectory.factor = 0.5
        a, b = (agent.update(frame / 60.0) for agent in agents)
        np.testing.assert_array_equal(a.dof, b.dof)
        assert agents[0].effective_weights() == agents[1].effective_weights()
    assert agents[0].effective_weights()["one"] == pytest.approx(0.5)  # presence 0.5
