"""The agent frame and the forward kinematics give, to the bit, what the frozen copies of
their code before the frame fast paths of issue 12 give (``reference_agent.py``: the
frame and ``Action.advance``; ``reference_kinematics.py``).

Random scripts of starts (full and partial weights, zero and non-zero fades, priority
takeovers, added mode, location modes), stops and modifies over actions that share DOF,
drive the location, output NaN or infinity, raise, and weigh through trajectories that
do not count their changes (the live-mocap availability, a scaled one): the postures
(bytes, so a -0 would show), the effective weights, the descriptions, the fault counts
and the kinematic states, one agent at a time and batched (``update_agents``).

Each test runs on both paths of the per-frame FK (the ``fk_path`` fixture): the numpy
path's transforms to the bit, the compiled kernel's (``mocapd.jit``) to 1e-12 (the
kernel composes in another order); the postures to the bit on both.
"""

from __future__ import annotations

import numpy as np
import pytest
from reference_agent import ReferenceAgent, reference_advance, reference_update_agents
from reference_kinematics import ReferenceKinematicState

from mocapd.animation.action import ADDED, BLENDED, ActionError, SpecialisedAction
from mocapd.animation.agent import Agent, _identity_selection, update_agents
from mocapd.animation.kinematics import KinematicState
from mocapd.animation.weights import WeightTrajectory
from mocapd.mocap.availability import AvailabilityTrajectory
from mocapd.models.humanoid import build_humanoid
from mocapd.rotations import quat_to_matrix


@pytest.fixture(scope="module")
def human():
    return build_humanoid()


class _Glitchy(SpecialisedAction):
    """Head flexion; NaN or infinity at the calls listed, raises from ``fail_at`` on."""

    kind = "glitchy-eq"
    modes = (BLENDED, ADDED)

    def __init__(self, name, skeleton, bad=(), fail_at=None):
        self.bad, self.fail_at = set(bad), fail_at
        self.calls = 0
        super().__init__(name, skeleton)

    def build_scope(self, skeleton):
        return {"HEAD"}, skeleton.body_parts["HEAD"], False

    def generate(self, t):
        self.calls += 1
        if self.fail_at is not None and self.calls >= self.fail_at:
            raise RuntimeError("generator bug")
        bad = self.calls in self.bad
        self.scope.values[:] = (np.inf if self.calls % 2 else np.nan) if bad else (
            0.3 * np.sin(t) + 0.01 * np.arange(self.scope.size))


class _Body(SpecialisedAction):
    """Most of the body and the location (as the live-mocap action): values with -0s and
    zeros, a location turning about +Y."""

    kind = "body-eq"

    def __init__(self, name, skeleton, whole=False):
        self.whole = whole
        super().__init__(name, skeleton)

    def build_scope(self, skeleton):
        parts = [p for p in skeleton.body_parts
                 if self.whole or p not in ("L_HAND", "R_HAND")]
        dof = np.concatenate([skeleton.body_parts[p] for p in parts])
        return set(parts), np.sort(dof), True

    def generate(self, t):
        n = self.scope.size
        values = 0.2 * np.sin(t + 0.1 * np.arange(n))
        values[::7] = -0.0
        values[3::11] = 0.0
        self.scope.values[:] = values
        c, s = np.cos(0.4 * t), np.sin(0.4 * t)
        self.scope.gm[:] = [[c, 0, s, 0.1 * t], [0, 1, 0, 0], [-s, 0, c, 0.2], [0, 0, 0, 1]]


class _Scaled(WeightTrajectory):
    """Hands out its weights times a factor, as new arrays, without counting them."""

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


class _CountedScaled(WeightTrajectory):
    """Weights times a factor, handed out as new arrays only when they change, each
    change counted in ``generation`` (so the agent may cache what it makes of them)."""

    __slots__ = ("_made_of", "_scaled", "_scaled_presence", "factor")
    counts_changes = True

    def __init__(self, n: int) -> None:
        super().__init__(n)
        self.factor = 1.0
        self._made_of = None
        self._scaled = self._scaled_presence = np.zeros(n)

    def value(self, t: float) -> np.ndarray:
        own = super().value(t)
        made_of = (own, self._p_out, self.factor)
        if self._made_of is None or any(a is not b for a, b in zip(made_of, self._made_of,
                                                                    strict=True)):
            self._scaled = own * self.factor
            self._scaled_presence = self._p_out * self.factor
            self._made_of = made_of
            self.generation += 1
        return self._scaled

    @property
    def current(self) -> np.ndarray:
        return self._scaled

    @property
    def presence(self) -> np.ndarray:
        return self._scaled_presence


def test_a_subclass_counting_its_changes_is_cached_and_one_that_does_not_is_not() -> None:
    assert WeightTrajectory.counts_changes and _CountedScaled.counts_changes
    assert not _Scaled.counts_changes
    assert AvailabilityTrajectory.counts_changes  # live mocap's weights count theirs too


def test_a_trajectory_that_counts_its_changes_gives_the_reference_frames(human) -> None:
    agents = []
    for cls in (Agent, ReferenceAgent):
        agent = cls("a", human)
        for name, part, mode in (("one", "L_L_ARM", None), ("two", "L_U_ARM", None),
                                 ("three", "R_U_ARM", ADDED)):
            action = agent.create_action("oscillate", name, parts=[part], amplitude=0.4)
            action.scope.trajectory = _CountedScaled(action.scope.size)
            agent.start(name, duration=0.1, weight=0.7, mode=mode)
        agents.append(agent)
    for frame in range(60):
        for agent in agents:
            for name in ("one", "two", "three"):
                agent.actions[name].scope.trajectory.factor = 1.0 - 0.05 * (frame // 9)
        t = frame / 64.0
        a, b = (agent.update(t) for agent in agents)
        _same_bytes(a.dof, b.dof, str(frame))
        assert agents[0].effective_weights() == agents[1].effective_weights(), frame
    assert agents[0]._layout.counted


def _agent(cls, human, name="a"):
    agent = cls(name, human)
    agent.create_action("oscillate", "arm", parts=["L_U_ARM", "L_L_ARM"], amplitude=0.4)
    agent.create_action("oscillate", "arm2", parts=["L_L_ARM"], amplitude=0.2, frequency=0.7)
    agent.create_action("breathing", "breath")
    agent.create_action("nod", "nod", count=0)
    agent.create_action("spin", "spin", speed=0.5)
    agent.create_action("spin", "spin2", speed=-0.3, axis=(0.0, 0.0, 1.0))
    agent.add_action(_Glitchy("glitch", human, bad={20, 21, 40, 41, 90}))
    agent.add_action(_Glitchy("fails", human, fail_at=60))
    body = agent.add_action(_Body("body", human))
    body.scope.trajectory = AvailabilityTrajectory(body.scope.size + 1, 0.1)
    scaled = agent.create_action("oscillate", "scaled", parts=["R_U_ARM"], amplitude=0.3)
    scaled.scope.trajectory = _Scaled(scaled.scope.size)
    return agent


_NAMES = ("arm", "arm2", "breath", "nod", "spin", "spin2", "glitch", "fails", "body", "scaled")


def _command(rng):
    """One random command: (method, action, arguments)."""
    name = _NAMES[int(rng.integers(len(_NAMES)))]
    kind = rng.choice(["start", "start", "stop", "modify"])
    duration = float(rng.choice([0.0, 0.0, 0.05, 0.2]))
    if kind == "start":
        kwargs = {"duration": duration, "weight": float(rng.choice([1.0, 1.0, 0.5, 0.3])),
                  "priority": int(rng.choice([0, 0, 0, 1, 3]))}
        if name in ("breath", "nod", "glitch", "arm2") and rng.uniform() < 0.3:
            kwargs["mode"] = ADDED
        if name in ("spin", "spin2", "body") and rng.uniform() < 0.3:
            kwargs["location"] = str(rng.choice(["offset", "dynamic"]))
        return "start", name, kwargs
    if kind == "stop":
        return "stop", name, {"duration": duration}
    return "modify", name, {"weight": float(rng.choice([1.0, 0.4])), "duration": duration}


def _same_bytes(a: np.ndarray, b: np.ndarray, what: str) -> None:
    assert a.dtype == b.dtype and a.shape == b.shape, what
    assert a.tobytes() == b.tobytes(), what


def _run_commands(agents, commands) -> None:
    for method, name, kwargs in commands:
        outcomes = []
        for agent in agents:
            try:
                getattr(agent, method)(name, **kwargs)
                outcomes.append(None)
            except ActionError as exc:
                outcomes.append(type(exc))
        assert len(set(outcomes)) == 1, (method, name, kwargs, outcomes)


def _disturb(agents, rng, frame) -> None:
    """The availability of the body's slots and the scaled trajectory's factor."""
    if rng.uniform() < 0.1:
        available = rng.uniform(size=agents[0].actions["body"].scope.size + 1) < 0.8
        for agent in agents:
            agent.actions["body"].scope.trajectory.set_available(available)
    if rng.uniform() < 0.05:
        for agent in agents:
            agent.actions["scaled"].scope.trajectory.factor = 1.0 - 0.02 * (frame % 9)


def _on_path(states, fk_path: str) -> None:
    """Every state runs the FK path under test."""
    for state in states:
        assert (state._kernel is not None) == (fk_path == "jit")


def _compare(fast: Agent, reference: Agent, a, b, frame, same_fk) -> None:
    _same_bytes(a.dof, b.dof, f"dof, frame {frame}")
    _same_bytes(a.gm, b.gm, f"gm, frame {frame}")
    assert fast.effective_weights() == reference.effective_weights(), frame
    assert fast.describe() == reference.describe(), frame
    for name in ("arm", "body", "glitch"):
        if name in fast.actions:
            assert fast.part_weights(name) == reference.part_weights(name), frame
    same_fk(fast.kinematics.joint_positions(), reference.kinematics.joint_positions(),
            f"joints, frame {frame}")
    same_fk(fast.kinematics.global_, reference.kinematics.global_, f"globals {frame}")
    _same_bytes(fast.kinematics.dof, reference.kinematics.dof, f"state dof {frame}")


@pytest.mark.parametrize("seed", range(6))
def test_random_scripts_give_the_reference_frames_to_the_bit(human, seed, fk_path,
                                                            same_fk) -> None:
    rng = np.random.default_rng(seed)
    fast, reference = _agent(Agent, human), _agent(ReferenceAgent, human)
    _on_path([fast.kinematics], fk_path)
    assert type(reference.kinematics) is ReferenceKinematicState
    assert all(type(a).advance is reference_advance for a in reference.actions.values())
    _run_commands((fast, reference), [("start", "body", {"duration": 0.0})])
    dt = 1.0 / 64.0
    for frame in range(260):
        t = frame * dt
        if rng.uniform() < 0.15:
            _run_commands((fast, reference), [_command(rng) for _ in range(
                int(rng.integers(1, 3)))])
        _disturb((fast, reference), rng, frame)
        if frame % 50 == 49:  # a time that goes back: counted, the last kept
            t -= 0.5
        a, b = fast.update(t), reference.update(t)
        _compare(fast, reference, a, b, frame, same_fk)
    assert fast.faults.snapshot() == reference.faults.snapshot()


@pytest.mark.parametrize("whole", [False, True])
def test_the_daemon_frame_one_live_action_at_full_weight(human, whole, fk_path,
                                                        same_fk) -> None:
    """The one blended action that drives the location at full weight (the identity
    selection of the weights, the sole location taken as it is), with sensors lost and
    back and the renormalising frames among them; ``whole``: every DOF driven."""
    fast, reference = Agent("a", human), ReferenceAgent("a", human)
    _on_path([fast.kinematics], fk_path)
    for agent in (fast, reference):
        body = agent.add_action(_Body("body", human, whole=whole))
        body.scope.trajectory = AvailabilityTrajectory(body.scope.size + 1, 0.1)
        agent.start("body", duration=0.0)
    rng = np.random.default_rng(7)
    for frame in range(300):
        if frame in (40, 150):
            available = rng.uniform(size=fast.actions["body"].scope.size + 1) < 0.7
            for agent in (fast, reference):
                agent.actions["body"].scope.trajectory.set_available(available)
        if frame in (60, 200):
            for agent in (fast, reference):
                agent.actions["body"].scope.trajectory.set_available(
                    np.ones(agent.actions["body"].scope.size + 1, dtype=bool))
        t = frame / 64.0
        a, b = fast.update(t), reference.update(t)
        _compare(fast, reference, a, b, frame, same_fk)
    assert fast._layout.weights[6] is not None  # the identity selection was in use


@pytest.mark.parametrize("count", [1, 3, 12])
def test_update_agents_gives_the_reference_batch_to_the_bit(human, count, fk_path,
                                                           same_fk) -> None:
    rng = np.random.default_rng(count)
    fast = [_agent(Agent, human, f"a{i}") for i in range(count)]
    _on_path([agent.kinematics for agent in fast], fk_path)
    reference = [_agent(ReferenceAgent, human, f"a{i}") for i in range(count)]
    for frame in range(120):
        t = frame / 64.0
        for i in range(count):
            if frame == 0 or rng.uniform() < 0.1:
                _run_commands((fast[i], reference[i]), [_command(rng)])
            _disturb((fast[i], reference[i]), rng, frame)
        got, want = update_agents(fast, t), reference_update_agents(reference, t)
        for i in range(count):
            _compare(fast[i], reference[i], got[i], want[i], frame, same_fk)


def test_kinematic_state_update_gives_the_reference_update_to_the_bit(human, fk_path,
                                                                     same_fk) -> None:
    rng = np.random.default_rng(3)
    lo, hi = human.dof_limits.T
    fast, owned, reference = (KinematicState(human), KinematicState(human),
                              ReferenceKinematicState(human))
    _on_path([fast, owned], fk_path)
    for frame in range(40):
        dof = rng.uniform(lo, hi)
        dof[::9] = -0.0
        q = rng.normal(size=4)
        gm = np.eye(4)
        gm[:3, :3] = quat_to_matrix(q / np.linalg.norm(q))
        gm[:3, 3] = rng.normal(size=3)
        if frame % 7 == 3:  # projective: the general path
            gm[3] = (0.01, 0.0, 0.0, 1.0)
        given = (dof.tolist(), gm.tolist()) if frame % 5 == 1 else (dof, gm)
        fast.update(*given)
        owned.update(dof.copy(), gm.copy(), copy=False)
        reference.update(*given)
        for state in (fast, owned):
            same_fk(state.joint_positions(), reference.joint_positions(), str(frame))
            same_fk(state.global_, reference.global_, str(frame))
            same_fk(state.local, reference.local, str(frame))
            _same_bytes(state.dof, reference.dof, str(frame))
            _same_bytes(state.gm, reference.gm, str(frame))
    dof = rng.uniform(lo, hi)
    fast.update(dof, np.eye(4))
    dof[:] = 0.0  # the default copies its inputs
    assert fast.dof.any()


def test_identity_selection_is_the_weighted_sum() -> None:
    """Where each DOF has one weight 1 and the rest 0, ``gathered[selection] + 0.0``
    is the bincount of the weighted sum, -0s included; anything else has no selection."""
    rng = np.random.default_rng(11)
    n = 20
    for _ in range(400):
        actions = int(rng.integers(1, 4))
        value_cols = np.concatenate([rng.choice(n, size=int(rng.integers(1, n)), replace=False)
                                     for _ in range(actions)]).astype(np.intp)
        cols = np.concatenate((value_cols, np.arange(n, dtype=np.intp)))
        weights = np.zeros(len(cols))
        for d in range(n):  # one entry of weight 1 per DOF
            weights[rng.choice(np.flatnonzero(cols == d))] = 1.0
        if rng.uniform() < 0.3:
            weights[int(rng.integers(len(weights)))] = rng.choice([0.5, 1.0, 1.0 - 1e-16])
        gathered = rng.normal(size=len(cols) + 5)
        gathered[rng.uniform(size=len(gathered)) < 0.3] = -0.0
        gathered[rng.uniform(size=len(gathered)) < 0.1] = 0.0
        want = np.bincount(cols, weights=weights * gathered[: len(cols)], minlength=n)
        selection = _identity_selection(weights, cols, n)
        one_each = bool((weights[weights != 0.0] == 1.0).all()) and bool(
            (np.bincount(cols[weights == 1.0], minlength=n) == 1).all())
        assert (selection is not None) == one_each
        if selection is not None:
            _same_bytes(gathered[selection] + 0.0, want, "selection")
