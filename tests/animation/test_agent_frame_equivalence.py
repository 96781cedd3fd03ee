"""The agent frame gives, to the bit, what the frozen copy of the agent before its usual
frame went into one compiled call gives (``reference_agent_frame.py``): the usual frame
(one action, the sole mover at full weight, nothing added, no corrections) gathered,
tested and blended by :func:`mocapd.animation.agent._sole_frame_kernel` from where the
values are, into arrays allocated for many frames at once, and
:meth:`Agent.effective_weights` after it without a numpy call.

Random scripts over that action (values and locations with NaN and infinity, a failing
generator, sensors lost and back, partial weights, fades, location modes, stops and
restarts, a second action now and then, the renormalising frames) and the general
scripts of ``test_frame_equivalence``: the postures (bytes), the effective weights, the
descriptions, the fault counts, the kinematic states, the last good values, held and
blended location; with JIT on and with ``MOCAPD_JIT=0`` (the ``fk_path`` fixture). And
what the frames keep (postures, last good values) is never written by later frames.
"""

from __future__ import annotations

import numpy as np
import pytest
import reference_agent_frame
from test_frame_equivalence import (
    _agent,
    _Body,
    _command,
    _disturb,
    _Glitchy,
    _run_commands,
    _same_bytes,
)

from mocapd import jit
from mocapd.actions.nod import NodAction
from mocapd.animation import agent as agent_module
from mocapd.animation.agent import Agent, _frame_kernel, _sole_frame_kernel, update_agents
from mocapd.mocap.availability import AvailabilityTrajectory
from mocapd.models.humanoid import build_humanoid
from protocol import posture_encoder

ReferenceAgent = reference_agent_frame.Agent

# The scripts' values hold +inf and -inf: the agent tests them without a floating-point
# warning (a warning from it fails the test); the frozen copy's test, a reduction's sum,
# warns as it always did.
pytestmark = [
    pytest.mark.filterwarnings("error::RuntimeWarning:mocapd.animation.agent"),
    pytest.mark.filterwarnings(
        "ignore:invalid value encountered in reduce:RuntimeWarning:reference_agent_frame"),
]


@pytest.fixture(scope="module")
def human():
    return build_humanoid()


class _BadBody(_Body):
    """:class:`_Body` with NaN or infinite values or location at the calls listed, and a
    generator that raises from ``fail_at`` on."""

    kind = "bad-body-eq"

    def __init__(self, name, skeleton, whole=False, bad_values=(), bad_gm=(), fail_at=None):
        self.bad_values, self.bad_gm, self.fail_at = set(bad_values), set(bad_gm), fail_at
        self.calls = 0
        super().__init__(name, skeleton, whole)

    def generate(self, t):
        self.calls += 1
        if self.fail_at is not None and self.calls >= self.fail_at:
            raise RuntimeError("generator bug")
        super().generate(t)
        if self.calls in self.bad_values:
            self.scope.values[self.calls % self.scope.size] = (
                np.nan if self.calls % 2 else -np.inf)
        if self.calls in self.bad_gm:
            self.scope.gm[self.calls % 3, 3] = np.inf if self.calls % 2 else np.nan


def _state(agent):
    """What a frame leaves in the agent besides its posture."""
    last_good = {name: None if a._last_good is None else a._last_good.tobytes()
                 for name, a in agent.actions.items()}
    return (last_good, agent._held_dof.tobytes(), agent._held_gm.tobytes(),
            agent._blend_gm.tobytes(), agent._view.tobytes(), agent.frames, agent.time,
            agent._fk_done)


def _compare(fast, reference, a, b, frame) -> None:
    _same_bytes(a.dof, b.dof, f"dof, frame {frame}")
    _same_bytes(a.gm, b.gm, f"gm, frame {frame}")
    assert fast.effective_weights() == reference.effective_weights(), frame
    assert fast.describe() == reference.describe(), frame
    assert _state(fast) == _state(reference), frame
    for name, action in fast.actions.items():
        other = reference.actions[name].scope
        _same_bytes(action.scope.effective, other.effective, f"{name} effective {frame}")
        assert action.scope.gm_effective == other.gm_effective, frame
    for got, want in ((fast.kinematics.global_, reference.kinematics.global_),
                      (fast.kinematics.joint_positions(),
                       reference.kinematics.joint_positions())):
        _same_bytes(np.asarray(got), np.asarray(want), f"kinematics, frame {frame}")
    _same_bytes(fast.kinematics.dof, reference.kinematics.dof, f"state dof {frame}")
    assert fast.faults.snapshot() == reference.faults.snapshot(), frame


def _daemon_agents(human, whole, seed):
    rng = np.random.default_rng(seed)
    bad_values = set(rng.choice(400, size=25, replace=False).tolist())
    bad_gm = set(rng.choice(400, size=15, replace=False).tolist())
    fail_at = int(rng.integers(250, 450)) if seed % 2 else None
    agents = []
    for cls in (Agent, ReferenceAgent):
        agent = cls("a", human)
        body = agent.add_action(_BadBody("body", human, whole, bad_values, bad_gm, fail_at))
        body.scope.trajectory = AvailabilityTrajectory(body.scope.size + 1, 0.1)
        agent.create_action("oscillate", "arm", parts=["L_U_ARM"], amplitude=0.4)
        agent.add_action(_Glitchy("glitch", human, bad={5, 6, 30}))
        agent.start("body", duration=0.0)
        agents.append(agent)
    return agents, rng


def _daemon_command(rng):
    roll = rng.uniform()
    if roll < 0.25:
        return "modify", "body", {"weight": float(rng.choice([1.0, 0.6])),
                                  "duration": float(rng.choice([0.0, 0.1]))}
    if roll < 0.45:
        return "stop", "body", {"duration": float(rng.choice([0.0, 0.05]))}
    if roll < 0.75:
        kwargs = {"duration": float(rng.choice([0.0, 0.0, 0.1]))}
        if rng.uniform() < 0.3:
            kwargs["location"] = str(rng.choice(["offset", "dynamic", "default"]))
        return "start", "body", kwargs
    name = str(rng.choice(["arm", "glitch"]))
    if rng.uniform() < 0.5:
        return "stop", name, {"duration": 0.0}
    kwargs = {"duration": 0.0}
    if name == "glitch" and rng.uniform() < 0.5:
        kwargs["mode"] = "added"
    return "start", name, kwargs


@pytest.mark.parametrize("whole", [False, True])
@pytest.mark.parametrize("seed", range(4))
def test_the_usual_frame_gives_the_reference_frames(human, whole, seed, fk_path) -> None:
    (fast, reference), rng = _daemon_agents(human, whole, seed)
    usual = 0
    for frame in range(420):
        t = frame / 64.0
        if rng.uniform() < 0.04:
            _run_commands((fast, reference), [_daemon_command(rng)])
        if frame % 50 == 25:  # the other actions do not stay long, the body comes back
            _run_commands((fast, reference), [
                ("stop", name, {"duration": 0.0}) for name in ("arm", "glitch")
                if fast.actions[name].state.value in ("starting", "active")])
        if frame % 50 == 35 and not fast.actions["body"].running:
            _run_commands((fast, reference), [("start", "body", {"duration": 0.0})])
        if rng.uniform() < 0.05:
            available = rng.uniform(size=fast.actions["body"].scope.size + 1) < (
                1.0 if rng.uniform() < 0.5 else 0.8)
            for agent in (fast, reference):
                agent.actions["body"].scope.trajectory.set_available(available)
        if frame % 97 == 96:  # a time that goes back: counted, the last kept
            t -= 0.5
        a, b = fast.update(t), reference.update(t)
        memo = fast._sole_weight
        usual += memo is not None and memo[0] == fast.frames
        _compare(fast, reference, a, b, frame)
    assert usual > 20 if fk_path == "jit" else usual == 0  # the usual frame ran (JIT on)


def _layered_agents(human, seed):
    """:func:`_daemon_agents` with breathing and an endless nod added on top of the body
    (the daemon's layered frame), the nod's values now and then NaN."""
    (fast, reference), rng = _daemon_agents(human, True, seed)
    bad_nod = set(rng.choice(400, size=10, replace=False).tolist())
    for agent in (fast, reference):
        agent.create_action("breathing", "breath")
        nod = agent.add_action(_BadNod("nod", human, bad=bad_nod))
        nod.set_params(count=0)
        agent.start("breath", duration=0.0)
        agent.start("nod", duration=0.0, mode="added")
    return (fast, reference), rng


class _BadNod(NodAction):
    """A nod whose values are NaN at the calls listed."""

    kind = "bad-nod-eq"

    def __init__(self, name, skeleton, bad=()):
        self.bad, self.calls = set(bad), 0
        super().__init__(name, skeleton)

    def generate(self, t):
        self.calls += 1
        super().generate(t)
        if self.calls in self.bad:
            self.scope.values[0] = np.nan


@pytest.mark.parametrize("seed", range(4))
def test_the_layered_usual_frame_gives_the_reference_frames(human, seed, fk_path) -> None:
    """The usual frame with one or two added actions (their fades, stops, restarts and
    NaN values among the body's own troubles) gives the reference frames, and the
    effective weights it reports without a numpy call are the reference's."""
    (fast, reference), rng = _layered_agents(human, seed)
    layered = 0
    for frame in range(420):
        t = frame / 64.0
        roll = rng.uniform()
        if roll < 0.04:
            _run_commands((fast, reference), [_daemon_command(rng)])
        elif roll < 0.08:
            name = str(rng.choice(["breath", "nod"]))
            duration = float(rng.choice([0.0, 0.1]))
            if fast.actions[name].running:
                command = ("modify", name, {"weight": float(rng.choice([1.0, 0.4])),
                                            "duration": duration})
                if rng.uniform() < 0.4:
                    command = ("stop", name, {"duration": duration})
            else:
                kwargs = {"duration": duration} | ({"mode": "added"} if name == "nod"
                                                   else {})
                command = ("start", name, kwargs)
            _run_commands((fast, reference), [command])
        if frame % 50 == 25:
            _run_commands((fast, reference), [
                ("stop", name, {"duration": 0.0}) for name in ("arm", "glitch")
                if fast.actions[name].state.value in ("starting", "active")])
        if frame % 50 == 35 and not fast.actions["body"].running:
            _run_commands((fast, reference), [("start", "body", {"duration": 0.0})])
        a, b = fast.update(t), reference.update(t)
        memo = fast._sole_weight
        if memo is not None and memo[0] == fast.frames:
            layered += bool(memo[4].added)
        _compare(fast, reference, a, b, frame)
    assert layered > 20 if fk_path == "jit" else layered == 0


@pytest.mark.parametrize("seed", range(3))
def test_general_scripts_give_the_reference_frames(human, seed, fk_path) -> None:
    rng = np.random.default_rng(100 + seed)
    fast, reference = _agent(Agent, human), _agent(ReferenceAgent, human)
    _run_commands((fast, reference), [("start", "body", {"duration": 0.0})])
    for frame in range(260):
        t = frame / 64.0
        if rng.uniform() < 0.1:
            _run_commands((fast, reference), [_command(rng)])
        _disturb((fast, reference), rng, frame)
        a, b = fast.update(t), reference.update(t)
        _compare(fast, reference, a, b, frame)


def test_update_agents_gives_the_reference_batch(human, fk_path) -> None:
    pairs = [_daemon_agents(human, i % 2 == 0, i)[0] for i in range(3)]
    fast = [p[0] for p in pairs]
    reference = [p[1] for p in pairs]
    for frame in range(150):
        t = frame / 64.0
        got = update_agents(fast, t)
        want = reference_agent_frame.update_agents(reference, t)
        for i in range(3):
            _compare(fast[i], reference[i], got[i], want[i], frame)


@pytest.mark.parametrize("frames", ["usual", "general"])
def test_what_the_frames_keep_is_never_written_again(human, frames, fk_path) -> None:
    """Postures, last good values and held locations of every frame (in arrays
    allocated for many frames at once) keep their bytes while later frames run: on the
    usual frame and on the frame kernel's other frames (several actions, one added)."""
    if frames == "usual":
        (fast, _), _ = _daemon_agents(human, True, 2)
    else:
        fast = _agent(Agent, human)
        for name, mode in (("arm", None), ("breath", "added"), ("spin", None)):
            fast.start(name, duration=0.0, mode=mode)
    kept = []
    for frame in range(200):
        posture = fast.update(frame / 64.0)
        arrays = [posture.dof, posture.gm, fast._held_gm, fast._blend_gm]
        arrays += [a._last_good for a in fast.actions.values() if a._last_good is not None]
        kept.append([(x, x.tobytes()) for x in arrays])
    for frame, arrays in enumerate(kept):
        for x, data in arrays:
            assert x.tobytes() == data, frame


def test_a_restarted_action_failing_at_once_holds_its_old_last_good(human, fk_path) -> None:
    """Its last good values are those of its last frame before the stop, many frames of
    other arrays later."""
    agents = []
    for cls in (Agent, ReferenceAgent):
        agent = cls("a", human)
        agent.add_action(_BadBody("body", human, True, fail_at=60))
        agent.start("body", duration=0.0)
        agents.append(agent)
    fast, reference = agents
    for frame in range(140):
        t = frame / 64.0
        if frame == 50:
            _run_commands(agents, [("stop", "body", {"duration": 0.0})])
        if frame == 120:
            _run_commands(agents, [("start", "body", {"duration": 0.1})])
        _compare(fast, reference, fast.update(t), reference.update(t), frame)
    assert fast.faults.snapshot() == reference.faults.snapshot()
    assert fast.faults.snapshot()


def test_the_sole_kernel_is_the_frame_kernel(human, monkeypatch) -> None:
    """On random inputs (-0s, values beyond the limits, any location layout, none, one
    or two added actions): what the gather then :func:`_frame_kernel` give, to the bit;
    nothing written but -1 for a NaN or infinity anywhere, -2 for lengths that do not
    match."""
    monkeypatch.delenv(jit.ENV, raising=False)
    if not jit.enabled():
        pytest.skip("numba is not importable")
    sole, frame = _sole_frame_kernel.compiled(), _frame_kernel.compiled()
    agent = Agent("a", human)
    fk_args = agent._fk
    rng = np.random.default_rng(5)
    n = human.n_dof
    limits = agent._limits
    for case in range(600):
        k = int(rng.integers(1, n + 1))
        value_cols = np.sort(rng.choice(n, size=k, replace=False)).astype(np.intp)
        cols = np.concatenate((value_cols, np.arange(n, dtype=np.intp)))
        weights = np.zeros(k + n)
        weights[:k] = 1.0
        free = np.ones(n)
        free[value_cols] = 0.0
        weights[k:] = free
        values = rng.normal(size=k) * 3.0
        values[rng.uniform(size=k) < 0.1] = -0.0
        if case % 5 == 4:  # huge values (beyond float32, squares overflowing, near the bound)
            values[int(rng.integers(k))] = float(rng.choice([1e39, 1e38, 9.99e37, 1e155,
                                                             -1e200, 1e308]))
        held = rng.normal(size=n)
        gm = np.eye(4)
        gm[:3, 3] = rng.normal(size=3)
        if case % 7 == 5:  # joints beyond the bound (or near it) from a far location
            gm[:3, 3] = float(rng.choice([5e37, 1e38, 1e39]))
        if case % 4 == 1:
            gm = gm.T.copy().T  # another layout
        bad = case % 6
        if bad == 1:
            values[int(rng.integers(k))] = np.nan
        elif bad == 2:
            held[int(rng.integers(n))] = np.inf
        elif bad == 3:
            gm[int(rng.integers(4)), int(rng.integers(4))] = -np.inf
        added = []  # (values, effective weights, DOF) of each added action
        for _ in range(case % 3):
            size = int(rng.integers(1, 9))
            added.append((rng.normal(size=size), rng.uniform(size=size),
                          rng.choice(n, size=size, replace=False).astype(np.intp)))
        if bad == 4 and added:
            added[-1][0][int(rng.integers(added[-1][0].size))] = np.nan
        (a, a_w, _), (b, b_w, _) = (added + [(np.zeros(0), np.zeros(0), None)] * 2)[:2]
        if case % 8 == 3 and added:  # an added action's values of another layout
            a = np.repeat(a, 2)[::2]
        added_dof = np.concatenate([np.zeros(0, dtype=np.intp)] + [d for _, _, d in added])
        added_weights = np.full(added_dof.size, 7.0)
        width = k + n + 16 + added_dof.size
        gathered = np.full(width, 7.0)
        out, gm_out, view = np.full(n, 7.0), np.full((4, 4), 7.0), np.full(n + 16, 7.0)
        held_in = held.copy()
        fk = fk_args if case % 2 else (np.zeros(0, dtype=np.intp), 0,
                                       np.zeros(0, dtype=np.intp), np.zeros((0, 0, 0)),
                                       np.zeros((0, 0, 0)))
        n_joints = agent.kinematics._plan.n_nodes if case % 2 else 0
        joints = np.full((n_joints, 3), 7.0)
        if case % 4 == 1:  # the bound without joints (a state's kinematics of its own)
            joints = np.full((0, 3), 7.0)
        done = sole(values, held, gm, a, a_w, b, b_w, added_dof, added_weights, gathered,
                    weights, cols, limits, out, view, gm_out, *fk, joints)
        if bad in (1, 2, 3) or (bad == 4 and added):
            assert done == -1
            assert (gathered == 7.0).all() and (out == 7.0).all() and (view == 7.0).all()
            assert (gm_out == 7.0).all() and held.tobytes() == held_in.tobytes()
            assert (joints == 7.0).all() and (added_weights == 7.0).all()
            continue
        want_gathered = np.concatenate((values, held_in, gm.reshape(16), a, b))
        _same_bytes(gathered, want_gathered, f"gathered {case}")
        want_out, want_gm, want_view = np.empty(n), np.empty((4, 4)), np.full(n + 16, 7.0)
        want_held = held_in.copy()
        want_weights = np.concatenate((a_w, b_w))
        _same_bytes(added_weights, want_weights, f"added weights {case}")
        want_done = frame(want_gathered.copy(), weights, cols, want_held, added_dof,
                          want_weights, k + n + 16, limits, want_out, want_view, True, gm,
                          want_gm, *fk)
        assert done & 1 == int(want_done), case
        if done & 1:  # the joints the kinematics state gives from those globals
            _same_bytes(joints, fk[4][:3, 3, :joints.shape[0]].T.copy(), f"joints {case}")
        else:
            assert (joints == 7.0).all()
        # within the bound: the encoder's own test passes on those arrays (and the DOF
        # alone); huge values, overflows, NaN fail both
        squares = np.vdot(want_out, want_out) + (np.vdot(joints, joints) if done & 1 else 0.0)
        if done & 2:
            assert squares < posture_encoder._SQUARES_MAX, case
            assert np.isfinite(want_out).all() and np.isfinite(joints).all()
        else:
            assert not squares < agent_module.SQUARES_BELOW, case
        _same_bytes(out, want_out, f"out {case}")
        _same_bytes(gm_out, want_gm, f"gm {case}")
        _same_bytes(view, want_view, f"view {case}")
        _same_bytes(held, want_held, f"held {case}")
    none = np.zeros(0)
    for gathered_size, a_size, a_w_size, dof_size in ((3 + n + 15, 0, 0, 0),
                                                      (3 + n + 18, 2, 1, 2),
                                                      (3 + n + 18, 2, 2, 1)):
        assert sole(np.zeros(3), np.zeros(n), np.eye(4), np.zeros(a_size), np.zeros(a_w_size),
                    none, none, np.zeros(dof_size, dtype=np.intp), np.zeros(dof_size),
                    np.zeros(gathered_size), np.zeros(3 + n), np.zeros(3 + n, dtype=np.intp),
                    limits, np.zeros(n), np.zeros(n + 16), np.zeros((4, 4)), *fk_args,
                    np.zeros((0, 3))) == -2
