"""The usual live-mocap frame as ONE compiled call (``live_mocap._usual_kernel``).

With JIT on, the usual frame's frame kernel and the solver's kernel run in one compiled
call (``OrientationSolver.solve``'s ``before``). Three actions side by side over random
and damaged streams (lost sensors and so held parents, NaN readings, a shoulder past 90
degrees and so gimbal locks the solver's kernel leaves to its numpy path, staggered,
repeated and missing sample times, stalls, several frames before an update): the
action with the one call, the same action making the two calls (``_usual_kernel``
None: the code before it), bit for bit (values, Global Motion, flags, stamps, sample
times, the rotation limit's counts, the solver's last-frame state), and the numpy path
(``MOCAPD_JIT=0``) to 1e-12; and the one-call action against the frozen copy of the
action before the call-count work (``reference_live_mocap``).
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import reference_live_mocap
from test_live_mocap_jit import _same
from test_live_mocap_reference_equivalence import _calibrate_and_start, _tracker_frames

from mocapd import jit
from mocapd.actions import live_mocap
from mocapd.animation.agent import Agent
from mocapd.drivers.frame import SensorFrame
from mocapd.mocap.placement import load_profile

pytestmark = pytest.mark.skipif(importlib.util.find_spec("numba") is None,
                                reason="numba is not installed")

SEGMENTS = load_profile("default-12").segments
ATOL = 1e-12


class _Counted:
    """The one call, counted by the solve kernel's answer (-2: the frame declined)."""

    def __init__(self, kernel):
        self.kernel = kernel
        self.answers: list[int] = []
        self.calls = 0

    def __call__(self, *args):
        self.calls += 1
        answer = self.kernel(*args)
        self.answers.append(answer[1])
        return answer


def _actions(skeleton, monkeypatch, **params):
    """(agent, action) pairs: one call, two calls, the numpy path."""
    params = dict(tracker_axes=["+z", "-x", "-y"], tracker_origin=[0.1, 2.0, -1.0],
                  **params)
    out = []
    for name, switch in (("one", None), ("two", None), ("numpy", "0")):
        if switch is None:
            monkeypatch.delenv(jit.ENV, raising=False)
        else:
            monkeypatch.setenv(jit.ENV, switch)
        agent = Agent(f"perf-{name}", skeleton)
        out.append((agent, agent.create_action("live-mocap", "live", **params)))
    monkeypatch.delenv(jit.ENV, raising=False)
    one, two, numpy_path = (action for _, action in out)
    assert one._usual_kernel is not None and one.solver.has_kernel
    two._usual_kernel = None
    assert numpy_path._frame_kernel is None and numpy_path._usual_kernel is None
    return out


def _bit_for_bit(new, old, where):
    """Two compiled actions' outputs and the solver state the next frame reads."""
    np.testing.assert_array_equal(new.scope.values, old.scope.values, err_msg=where)
    if old.scope.gm is not None:
        np.testing.assert_array_equal(new.scope.gm, old.scope.gm, err_msg=where)
    assert new.flags == old.flags, where
    assert new.sample_time_ns == old.sample_time_ns, where
    assert {k: v for k, v in new.stamps.items() if k != "solved"} == \
        {k: v for k, v in old.stamps.items() if k != "solved"}, where
    a, b = new.solver, old.solver
    assert a.refused == b.refused, where
    np.testing.assert_array_equal(a.refused_now, b.refused_now, err_msg=where)
    assert a._steps_over == b._steps_over, where
    assert a._buffer == b._buffer, where
    for name in ("_previous", "_previous_alt", "_published", "_raw"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), (where, name)
        if x is not None:
            np.testing.assert_array_equal(x, y, err_msg=f"{where} {name}")
    np.testing.assert_array_equal(new.aligner._history, old.aligner._history,
                                  err_msg=where)
    np.testing.assert_array_equal(new._held_rot, old._held_rot, err_msg=where)


def _damaged_frames(rng, pos, quat, orientation_only, nan_orientation):
    """(frame, kind) of a damaged stream of the tracker's readings (kind 18: no update
    after it, 19: two updates); NaN orientations flagged valid only with
    ``nan_orientation``."""
    valid = np.ones(len(SEGMENTS), dtype=bool)
    t_ns = int(1e9)
    for i in range(len(pos)):
        kind = int(rng.integers(40))
        t_ns += int(1e9 / 64) if kind != 39 else int(rng.choice([0.05e9, 0.4e9]))
        v = valid.copy()
        if kind < 6:                               # lost: held parents
            v[rng.integers(12, size=1 + kind % 2)] = False
        elif kind == 6:
            v[:] = False
        sample = np.full(len(SEGMENTS), t_ns, dtype=np.int64)
        if 8 <= kind < 12:                         # stations in turn
            sample = t_ns - rng.integers(0, 12_000_000, len(SEGMENTS))
        elif kind == 12:                           # a repeated frame
            sample[:] = t_ns - int(1e9 / 64)
        elif kind == 13:
            sample = None
        elif kind == 14:                           # one reading older than the bound
            sample[rng.integers(12)] -= int(0.2e9)
        p, q = pos[i].copy(), quat[i] * rng.choice([-1.0, 1.0], (len(SEGMENTS), 1))
        if kind == 20 and nan_orientation:         # a NaN reading, flagged valid
            q[rng.integers(12)] = np.nan
        elif kind == 21:
            p[rng.integers(12)] = np.nan
        if orientation_only:
            p = np.full_like(p, np.nan)
        yield SensorFrame("tracker", 100 + i, p, q, v, t_ns, has_position=not
                          orientation_only, sample_ns=sample), kind


# (seeds whose random poses the solver's kernel mostly solves itself, but 0: a shoulder
# past 90 degrees, near its gimbal lock, in most frames: its numpy path's)
@pytest.mark.parametrize("seed", [0, 1, 4, 6, 7])
@pytest.mark.parametrize("params", [{}, {"drive_location": False}, {"max_joint_step": 8.0},
                                    {"lock_resolution": 0.0}])
def test_one_call_equals_two_calls_and_the_numpy_path(skeleton, monkeypatch, seed, params):
    rng = np.random.default_rng(100 + seed)
    pairs = _actions(skeleton, monkeypatch, **params)
    (_, one), (_, two), (_, numpy_path) = pairs
    counted = one._usual_kernel = _Counted(one._usual_kernel)
    frames = 300
    pos, quat = _tracker_frames(skeleton, one, rng, frames, shoulder_past_90=seed == 0)
    valid = np.ones(len(SEGMENTS), dtype=bool)
    for _, action in pairs:
        cal = action.calibrate(window_s=0.05)
        k = 0
        while cal.result is None:
            action.feed(SensorFrame("tracker", k, pos[0], quat[0], valid, int(k * 1e7)))
            k += 1
    for agent, _ in pairs:
        agent.start("live", duration=0.0)
        agent.update(0.0)
    # the solver's own kernel, called apart from the one call
    alone = []
    solve_kernel = one.solver._solve_kernel

    def counted_alone(*args):
        alone.append(1)
        return solve_kernel(*args)

    one.solver._solve_kernel = counted_alone
    # (seed 6: NaN orientations flagged valid, where the compiled and the numpy paths
    # already differed before the one call: there the one call against the two only)
    nan_orientation = seed == 6
    for frame, kind in _damaged_frames(rng, pos, quat, seed == 4, nan_orientation):
        for _, action in pairs:
            action.feed(SensorFrame(**{f: getattr(frame, f) for f in frame.__slots__}))
        if kind == 18:
            continue
        t = frame.received_ns * 1e-9
        for _ in range(1 + (kind == 19)):
            for agent, _ in pairs:
                agent.update(t)
            where = f"frame {frame.received_ns} kind {kind}"
            _bit_for_bit(one, two, where)
            if not nan_orientation:
                _same(one, numpy_path, where)
            t += 0.004
    answers = counted.answers
    solved = sum(a != -2 for a in answers)
    assert solved > frames // 3                  # the one call made most frames
    assert alone                                 # the other frames: the solver alone
    if seed == 0:
        assert answers.count(-1) > frames // 3   # a gimbal lock: the numpy path solved
    else:
        assert sum(a >= 0 for a in answers) > frames // 3


def test_one_call_equals_the_frozen_action(skeleton, monkeypatch):
    """The one call against reference_live_mocap (the action before issue 12's work)."""
    monkeypatch.delenv(jit.ENV, raising=False)
    rng = np.random.default_rng(101)
    params = dict(tracker_axes=["+z", "-x", "-y"], tracker_origin=[0.1, 2.0, -1.0])
    agent_n, agent_o = Agent("new", skeleton), Agent("old", skeleton)
    new = agent_n.create_action("live-mocap", "live", carry=False, **params)
    old = agent_o.add_action(reference_live_mocap.LiveMocapAction("live", skeleton,
                                                                  **params))
    counted = new._usual_kernel = _Counted(new._usual_kernel)
    pos, quat = _tracker_frames(skeleton, new, rng, 400, shoulder_past_90=False)
    valid = np.ones(len(SEGMENTS), dtype=bool)
    _calibrate_and_start(((agent_n, new), (agent_o, old)), pos[0], quat[0], valid)
    t_ns = int(1e9)
    for i in range(len(pos)):
        kind = i % 40
        t_ns += int(1e9 / 64) if kind != 39 else int(0.4e9)
        v = valid.copy()
        if 10 <= kind < 14:                      # held parents for a while
            v[[(i // 40) % 12, (i // 40 + 5) % 12][: 1 + (i // 40) % 2]] = False
        sample = np.full(len(SEGMENTS), t_ns, dtype=np.int64)
        if 28 <= kind < 31:
            sample = t_ns - rng.integers(0, 20_000_000, len(SEGMENTS))
        q = quat[i] * rng.choice([-1.0, 1.0], (len(SEGMENTS), 1))
        frame = SensorFrame("tracker", 100 + i, pos[i], q, v, t_ns, sample_ns=sample)
        for action in (new, old):
            action.feed(frame)
        t = t_ns * 1e-9
        for action in (new, old):
            action.execute(t)
        np.testing.assert_allclose(new.scope.values, old.scope.values, rtol=0.0,
                                   atol=ATOL, err_msg=f"frame {i}")
        np.testing.assert_allclose(new.scope.gm, old.scope.gm, rtol=0.0, atol=ATOL)
        assert new.flags == old.flags, i
        assert new.sample_time_ns == old.sample_time_ns
    assert sum(a >= 0 for a in counted.answers) > 200


def test_the_one_call_is_built_with_its_callees(monkeypatch):
    """The combined kernel is built with (and after) the two it calls, and with the
    switch off neither it nor they are."""
    monkeypatch.delenv(jit.ENV, raising=False)
    assert live_mocap._usual_kernel.calls == (live_mocap._frame_kernel,
                                              live_mocap._solve_kernel)
    assert live_mocap._usual_kernel.compiled() is not None
    assert live_mocap._frame_kernel._compiled is not None
    assert live_mocap._solve_kernel._compiled is not None
    monkeypatch.setenv(jit.ENV, "0")
    assert live_mocap._usual_kernel.compiled() is None


def test_frames_of_other_array_types_take_the_numpy_path(skeleton, monkeypatch):
    """float32 readings: the one call declines them (numba's TypeError), as the frame
    kernel does, and the numpy path makes those frames as with the switch off."""
    pairs = _actions(skeleton, monkeypatch)
    (_, one), (_, two), (_, numpy_path) = pairs
    counted = one._usual_kernel = _Counted(one._usual_kernel)
    rng = np.random.default_rng(101)
    pos, quat = _tracker_frames(skeleton, one, rng, 60, shoulder_past_90=False)
    valid = np.ones(len(SEGMENTS), dtype=bool)
    for _, action in pairs:
        cal = action.calibrate(window_s=0.05)
        k = 0
        while cal.result is None:
            action.feed(SensorFrame("tracker", k, pos[0], quat[0], valid, int(k * 1e7)))
            k += 1
    for agent, _ in pairs:
        agent.start("live", duration=0.0)
        agent.update(0.0)
    t_ns = int(1e9)
    for i in range(1, len(pos)):
        t_ns += int(1e9 / 64)
        single = i % 3 == 0
        p = pos[i].astype(np.float32) if single else pos[i]
        q = quat[i].astype(np.float32) if single else quat[i]
        for _, action in pairs:
            action.feed(SensorFrame("tracker", 100 + i, p, q, valid, t_ns,
                                    sample_ns=np.full(len(SEGMENTS), t_ns, dtype=np.int64)))
        for agent, _ in pairs:
            agent.update(t_ns * 1e-9)
        _bit_for_bit(one, two, f"frame {i}")
        _same(one, numpy_path, f"frame {i}")
    assert counted.answers                      # the other frames: the one call
    assert counted.calls - len(counted.answers) >= 15   # (declined: numba's TypeError)
