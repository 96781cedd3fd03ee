"""The compiled kernels of the live-mocap frame give what the numpy path gives.

With JIT on (``mocapd.jit``) the usual frame is one call of ``live_mocap._frame_kernel``:
a whole device's frame of every sensor valid into the readings and the aligner's
history, the alignment, segment rotations and placement; with ``MOCAPD_JIT=0`` the
numpy operations run. Here two
actions, one of each, run side by side over random and damaged streams (lost sensors,
short gaps the aligner carries, stalls that make the device stale, staggered and
repeated sample times, frames without sample times, orientation-only devices, more
sensors than the placement, smoothing and alignment modes switched while running): the
same joint angles and Global Motion (to 1e-12: the kernel sums the quadratic form's
products in its own order, ``_frame_kernel``), flags, sample times, availability and
aligner history (bit for bit). The kernels are also called directly against the numpy
pieces, and a process with ``MOCAPD_JIT=0`` runs the numpy path without numba.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from support.python_process import run_python
from test_live_mocap_reference_equivalence import _tracker_frames

from mocapd import jit
from mocapd.actions import live_mocap
from mocapd.animation.agent import Agent
from mocapd.drivers.frame import SensorFrame
from mocapd.mocap.placement import load_profile
from mocapd.mocap.time_alignment import TimeAligner
from mocapd.rotations import _IDENTITY_FLAT

pytestmark = pytest.mark.skipif(importlib.util.find_spec("numba") is None,
                                reason="numba is not installed")

SEGMENTS = load_profile("default-12").segments
ATOL = 1e-12


def _pair(skeleton, monkeypatch, **params):
    """(agent, action) with the kernels and (agent, action) on the numpy path."""
    params = dict(tracker_axes=["+z", "-x", "-y"], tracker_origin=[0.1, 2.0, -1.0],
                  **params)
    out = []
    for switch in (None, "0"):
        if switch is None:
            monkeypatch.delenv(jit.ENV, raising=False)
        else:
            monkeypatch.setenv(jit.ENV, switch)
        agent = Agent(f"perf-{switch}", skeleton)
        out.append((agent, agent.create_action("live-mocap", "live", **params)))
    monkeypatch.delenv(jit.ENV, raising=False)
    assert out[0][1]._frame_kernel is not None
    assert out[1][1]._frame_kernel is None
    return out


def _same(new, old, where):
    np.testing.assert_allclose(new.scope.values, old.scope.values, rtol=0.0, atol=ATOL,
                               err_msg=where)
    if old.scope.gm is not None:
        np.testing.assert_allclose(new.scope.gm, old.scope.gm, rtol=0.0, atol=ATOL,
                                   err_msg=where)
    assert new.flags == old.flags, where
    assert new.sample_time_ns == old.sample_time_ns, where
    np.testing.assert_array_equal(new.scope.trajectory._avail_target,
                                  old.scope.trajectory._avail_target, err_msg=where)
    np.testing.assert_array_equal(new.aligner._history, old.aligner._history, err_msg=where)
    assert new.aligner._uniform_s == old.aligner._uniform_s, where
    if new.aligner._uniform_s is not None:
        assert new.aligner._uniform_before_s == old.aligner._uniform_before_s, where
    assert {k: v for k, v in new.stamps.items() if k != "solved"} == \
        {k: v for k, v in old.stamps.items() if k != "solved"}, where
    assert (new.stamps["solved"] is None) == (old.stamps["solved"] is None), where
    np.testing.assert_array_equal(new._valid, old._valid, err_msg=where)
    np.testing.assert_array_equal(new.solver.refused_now, old.solver.refused_now)
    assert new.solver.refused == old.solver.refused, where


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("params", [{}, {"carry": False}, {"align": "predict"},
                                    {"drive_location": False}, {"max_joint_step": 20.0}])
def test_kernel_and_numpy_actions_agree_on_damaged_streams(skeleton, monkeypatch, seed,
                                                           params):
    rng = np.random.default_rng(seed)
    (agent_k, new), (agent_n, old) = _pair(skeleton, monkeypatch, **params)
    frames = 240
    pos, quat = _tracker_frames(skeleton, new, rng, frames, shoulder_past_90=False)
    valid = np.ones(len(SEGMENTS), dtype=bool)
    for action in (new, old):
        cal = action.calibrate(window_s=0.05)
        k = 0
        while cal.result is None:
            action.feed(SensorFrame("tracker", k, pos[0], quat[0], valid, int(k * 1e7)))
            k += 1
    for agent in (agent_k, agent_n):
        agent.start("live", duration=0.0)
        agent.update(0.0)
    orientation_only = seed % 3 == 2
    t_ns = int(1e9)
    usual = []
    kernel_frame = new._usual_frame

    def counted(cal):
        done = kernel_frame(cal)
        usual.append(done)
        return done

    new._usual_frame = counted
    for i in range(frames):
        kind = int(rng.integers(40))
        t_ns += int(1e9 / 64) if kind != 39 else int(rng.choice([0.05e9, 0.4e9]))
        v = valid.copy()
        if kind < 6:                               # lost: one frame, or a few in a row
            v[rng.integers(12, size=1 + kind % 2)] = False
        elif kind == 6:
            v[:] = False                           # every sensor lost
        sample = np.full(len(SEGMENTS), t_ns, dtype=np.int64)
        if 8 <= kind < 12:                         # stations in turn
            sample = t_ns - rng.integers(0, 12_000_000, len(SEGMENTS))
        elif kind == 12:                           # a repeated frame
            sample[:] = t_ns - int(1e9 / 64)
        elif kind == 13:
            sample = None                          # every sensor at the receive time
        elif kind == 14:                           # one reading older than the bound
            sample[rng.integers(12)] -= int(0.2e9)
        p, q = pos[i], quat[i] * rng.choice([-1.0, 1.0], (len(SEGMENTS), 1))
        if kind == 15:                             # more sensors than the placement
            p = np.concatenate([p, rng.normal(size=(2, 3))])
            q = np.concatenate([q, [[1.0, 0, 0, 0]] * 2])
            v = np.concatenate([v, [True, False]])
            sample = None
        if orientation_only:
            p = np.full_like(p, np.nan)
        if kind == 16 and i % 80 == 16:            # switches while running
            for action in (new, old):
                action.set_params(smoothing=not action.params["smoothing"])
        if kind == 17 and i % 60 == 17:
            for action in (new, old):
                action.set_params(align_bound=float(rng.choice([0.1, 0.01])))
        frame = SensorFrame("tracker", 100 + i, p, q, v, t_ns, has_position=not
                            orientation_only, sample_ns=sample)
        for action in (new, old):
            action.feed(SensorFrame(**{f: getattr(frame, f) for f in frame.__slots__}))
        if kind == 18:
            continue                               # two frames before the next update
        t = t_ns * 1e-9
        for _ in range(1 + (kind == 19)):          # the loop runs again without a frame
            for agent in (agent_k, agent_n):
                agent.update(t)
            _same(new, old, f"frame {i} kind {kind}")
            t += 0.004
    assert sum(usual) > frames // 3                # the kernel ran for most frames


def test_the_kernel_adds_as_add_readings_bit_for_bit(monkeypatch):
    """Random frames into two aligners: one through ``_frame_kernel`` (``_ADD``), one through
    ``add_readings`` / ``add_all_readings`` (where the kernel declines, both through the
    numpy path): the same history, uniform times and readings, and nothing written by a
    declined call."""
    monkeypatch.delenv(jit.ENV, raising=False)
    kernel = live_mocap._frame_kernel.compiled()
    rng = np.random.default_rng(3)
    for n, extra in ((12, 0), (4, 3), (1, 0)):
        new, old = TimeAligner(n, depth=4), TimeAligner(n, depth=4)
        readings_new, readings_old = np.zeros((n, 7)), np.zeros((n, 7))
        valid_out = np.zeros(n, dtype=bool)
        t = 1_000_000_000
        taken = declined = 0
        for k in range(400):
            kind = int(rng.integers(8))
            t += int(rng.integers(1, 20_000_000))
            m = n + extra
            pos = rng.normal(size=(m, 3))
            quat = rng.normal(size=(m, 4))
            valid = rng.uniform(size=m) > (0.1 if kind == 0 else 0.0)
            has_position = kind != 1
            if kind == 2:
                sample = t - rng.integers(0, 30_000_000, m)    # in turn, some repeated
            elif kind == 3:
                sample = np.full(m, t - 40_000_000)            # older than the last
            else:
                sample = np.full(m, t, dtype=np.int64)
            timed = kind != 4
            before = (new._history.copy(), readings_new.copy(), valid_out.copy())
            code, uniform, oldest, _ = kernel(
                live_mocap._ADD, pos if k % 5 else pos[::-1][::-1], quat, valid,
                sample if timed else live_mocap._NO_SAMPLES, t * 1e-9, has_position,
                readings_new, valid_out, new._history, 0.0, *_frame_buffers(n))
            readings_old[:, :3] = pos[:n] if has_position else np.nan
            readings_old[:, 3:] = quat[:n]
            if valid[:n].all():
                if timed:
                    old.add_readings(sample[:n] * 1e-9, readings_old)
                else:
                    old.add_all_readings(t * 1e-9, readings_old)
            if code == 0:
                declined += 1
                np.testing.assert_array_equal(new._history, before[0])
                np.testing.assert_array_equal(readings_new, before[1])
                np.testing.assert_array_equal(valid_out, before[2])
                if valid[:n].all():       # (the numpy path takes the frame)
                    new._history[...] = old._history
                continue
            taken += 1
            assert valid[:n].all()
            np.testing.assert_array_equal(readings_new, readings_old)
            assert valid_out.all()
            np.testing.assert_array_equal(new._history, old._history)
            if code == 1:
                assert old._uniform_s is not None and old._uniform_rows is None
                assert (uniform, oldest) == (old._uniform_s, old._uniform_before_s)
                assert uniform.__class__ is float and oldest.__class__ is float
            else:
                assert old._uniform_s is None
            valid_out[:] = False
        assert taken > 100 and declined > 50


def _frame_buffers(n):
    """_frame_kernel's arguments after the add's, for an add alone."""
    return (np.zeros((n, 3)), np.zeros((n, 4)), np.zeros((n, 9, 16)), np.zeros((n, 3, 3)),
            np.zeros(18), -1, np.eye(4))


def test_the_frame_kernel_equals_the_numpy_pieces(monkeypatch):
    """``_frame_kernel`` on random histories, maps and placements against
    ``_align_uniform``, the quadratic form by numpy's matmul and ``_place``'s formula:
    aligned readings bit for bit, rotations to 1e-15, the location bit for bit from the
    kernel's own rotation."""
    monkeypatch.delenv(jit.ENV, raising=False)
    kernel = live_mocap._frame_kernel.compiled()
    rng = np.random.default_rng(4)
    for trial in range(200):
        n = int(rng.integers(1, 16))
        aligner = TimeAligner(n, depth=3)
        aligner._history[...] = rng.normal(size=aligner._history.shape)
        if trial % 4 == 0:
            aligner.positions[rng.uniform(size=(n, 3, 3)) < 0.2] = np.nan
        want = aligner._align_uniform(1.0, None)
        want_pos, want_q = want.position.copy(), want.orientation.copy()
        quadratic = rng.normal(size=(n, 9, 16))
        qq = want_q[:, :, None] * want_q[:, None, :]
        want_rot = (np.matmul(quadratic, qq.reshape(n, 16, 1))[:, :, 0] +
                    _IDENTITY_FLAT).reshape(n, 3, 3)
        out_pos, out_q = np.zeros((n, 3)), np.zeros((n, 4))
        rot = np.zeros((n, 3, 3))
        place = np.concatenate([rng.normal(size=15), np.zeros(3)])
        loc = place[15:]
        location = int(rng.integers(-1, n))
        gm = np.eye(4)
        readings = np.zeros((n, 7))
        valid = np.ones(n, dtype=bool)
        # the aligner's uniform time: its ns rounded half to even, as round() does
        uniform = (rng.uniform(1e9, 2e9) * 1e9 if trial % 3 else
                   float(rng.integers(10 ** 9, 10 ** 10)) + 0.5) * 1e-9
        done, _, _, sample_ns = kernel(
            live_mocap._FRAME, readings, readings, valid, live_mocap._NO_SAMPLES, uniform,
            False, readings, valid, aligner._history, 0.0, out_pos, out_q, quadratic, rot,
            place, location, gm)
        assert done & live_mocap._FRAME_DONE
        assert sample_ns == round(uniform * 1e9) and sample_ns.__class__ is int
        np.testing.assert_array_equal(readings, 0.0)
        np.testing.assert_array_equal(out_pos, want_pos)
        np.testing.assert_array_equal(out_q, want_q)
        np.testing.assert_allclose(rot, want_rot, rtol=0.0, atol=1e-15 * (
            1 + np.abs(quadratic).sum(axis=2).max()))
        if location < 0:
            np.testing.assert_array_equal(gm, np.eye(4))
            continue
        np.testing.assert_array_equal(gm[:3, :3], rot[location])
        x, y, z = (0.0 if v != v else v for v in out_pos[location].tolist())
        (m0, m1, m2), (tx, ty, tz) = place[:9].reshape(3, 3).tolist(), place[9:12].tolist()
        p = (m0[0] * x + m0[1] * y + m0[2] * z + tx, m1[0] * x + m1[1] * y + m1[2] * z + ty,
             m2[0] * x + m2[1] * y + m2[2] * z + tz)
        ox, oy, oz = place[12:15].tolist()
        r = rot[location].tolist()
        expect = [p[i] + (r[i][0] * ox + r[i][1] * oy + r[i][2] * oz) for i in range(3)]
        assert loc.tolist() == expect
        assert gm[:3, 3].tolist() == expect


_PROBE = """
import sys
from mocapd.animation.agent import Agent
from mocapd.models.humanoid import build_humanoid
action = Agent("a", build_humanoid()).create_action("live-mocap", "live")
print(action._frame_kernel is not None, "numba" in sys.modules)
"""


def test_a_process_with_the_switch_off_runs_the_numpy_path_without_numba():
    assert run_python(_PROBE, **{jit.ENV: "0"}) == "False False"


def test_a_process_with_the_switch_on_runs_the_kernels():
    assert run_python(_PROBE) == "True True"
