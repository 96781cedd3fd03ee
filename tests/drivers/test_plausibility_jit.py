"""The compiled kernel of the plausibility stage's usual frame decides as its numpy path.

With JIT on (``mocapd.jit``) ``PlausibilityFilter`` tests and takes the usual frame
(``_check_steady``) in one call of ``_steady_kernel``; with ``MOCAPD_JIT=0`` it runs the
numpy operations. Two stages, one of each, run side by side over many random streams
(steady motion, some near the limits, spikes and sustained jumps, lost sensors and
sensors lost for stretches, NaN readings, single-word sign flips, bursts, late reads and
gaps; with and without positions, every limit set, the sign-flip test on and off):
every frame's accepted readings, rejection count and fault counts must be the same, the
turn rates within ``JIT_RTOL`` (the kernel's arc cosine is the C library's, numpy's is
its own) and every other held value bit for bit. A process with ``MOCAPD_JIT=0`` runs
the numpy path and never imports numba.
"""

from __future__ import annotations

import dataclasses
import importlib.util

import numpy as np
import pytest
from support.python_process import run_python
from test_plausibility_equivalence import (
    JIT_RTOL,
    LIMITS,
    SHAPES,
    STATE,
    assert_same,
    same_held,
    stream,
)
from test_plausibility_fast_equivalence import _flip_some

from mocapd import jit
from mocapd.drivers import plausibility
from mocapd.drivers.frame import SensorFrame
from mocapd.faults import FaultCounter

pytestmark = pytest.mark.skipif(importlib.util.find_spec("numba") is None,
                                reason="numba is not installed")

HELD = ("_ref_t", "_ref_rt", "_seen_t", "_rates")
SCALARS = ("_t", "_rates_t", "_last_ns", "period", "rejected", "_steady", "_steady_t",
           "_steady_rt", "_mask_bytes")


def _stages(limits: plausibility.PlausibilityLimits, monkeypatch: pytest.MonkeyPatch
            ) -> tuple[plausibility.PlausibilityFilter, plausibility.PlausibilityFilter]:
    """(kernel stage, numpy stage) of ``limits``."""
    monkeypatch.delenv(jit.ENV, raising=False)
    compiled = plausibility.PlausibilityFilter(limits, FaultCounter("d"), "d")
    monkeypatch.setenv(jit.ENV, "0")
    numpy_path = plausibility.PlausibilityFilter(limits, FaultCounter("d"), "d")
    monkeypatch.delenv(jit.ENV)
    assert compiled._kernel is not None
    assert numpy_path._kernel is None
    return compiled, numpy_path


def _steady_stream(rng: np.random.Generator, n: int, has_position: bool, period_ns: int,
                   frames: int):
    """Frames of ``n`` sensors in the usual motion (below the sign-flip thresholds, so
    the usual frame's test decides most of them), with now and then a sensor lost for a
    few frames or a stretch, a NaN reading, a far jump, a spike and a sign flip."""
    pos = rng.uniform(-1, 1, (n, 3))
    quat = rng.normal(size=(n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    speed = rng.uniform(0, 2.0, n) * rng.choice([0.0, 1.0], n, p=[0.2, 0.8])
    rate = rng.uniform(0, 10.0, n) * rng.choice([0.0, 1.0], n, p=[0.2, 0.8])
    lost = np.zeros(n, dtype=np.int64)
    t_ns = 10**9
    dt = period_ns / 1e9
    for _ in range(frames):
        t_ns += period_ns + int(rng.normal(0, period_ns * 0.02))
        step = rng.normal(size=(n, 3))
        step *= (speed * dt / np.linalg.norm(step, axis=1))[:, None]
        pos = pos + step
        axis = rng.normal(size=(n, 3))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        half = rate * dt / 2
        turn = np.concatenate([np.cos(half)[:, None], axis * np.sin(half)[:, None]], 1)
        w1, v1, w2, v2 = quat[:, :1], quat[:, 1:], turn[:, :1], turn[:, 1:]
        quat = np.concatenate([w1 * w2 - np.sum(v1 * v2, 1, keepdims=True),
                               w1 * v2 + w2 * v1 + np.cross(v1, v2)], 1)
        if rng.random() < 0.03:
            lost[int(rng.integers(n))] = rng.choice([1, 2, 40])
        valid = lost == 0
        lost[lost > 0] -= 1
        p, q = pos.copy(), quat.copy()
        event = rng.random()
        i = int(rng.integers(n))
        if event < 0.01:
            q[i] = np.nan
        elif event < 0.03:  # a jump: sustained (the motion follows it) or a spike
            jump = rng.normal(scale=0.3, size=3)
            p[i] += jump
            if rng.random() < 0.5:
                pos[i] += jump
        elif event < 0.05:
            q[i, int(rng.integers(4))] *= -1
        elif event < 0.07:
            p[i, int(rng.integers(3))] *= -1
        if not has_position:
            p[:] = np.nan
        yield p, q, valid, t_ns


def _counting(stage: plausibility.PlausibilityFilter) -> dict[int, int]:
    """Count the kernel's answers of ``stage`` (1 taken, 0 not, -1 not its shapes, -2
    not the steady mask: the old mask compare before the kernel)."""
    kernel = stage._kernel
    answers = {1: 0, 0: 0, -1: 0, -2: 0}

    def counted(*args):
        done = kernel(*args)
        answers[done] += 1
        return done

    stage._kernel = counted
    return answers


def _compare(numpy_path, compiled, where: str) -> None:
    for key in STATE + HELD:
        same_held(getattr(numpy_path, key), getattr(compiled, key), key, True, where)
    for key in SCALARS:
        assert getattr(numpy_path, key) == getattr(compiled, key), f"{where}: {key}"
    assert_same(numpy_path._mask, compiled._mask, where)
    assert numpy_path.faults.snapshot() == compiled.faults.snapshot(), where


def _random_limits(rng: np.random.Generator, n: int) -> plausibility.PlausibilityLimits:
    """One of the equivalence tests' limit sets, or random limits (per sensor or not)."""
    kind = rng.choice([*sorted(LIMITS), "random", "random"])
    if kind != "random":
        kw = dict(LIMITS[kind])
        for key in ("speed", "turn_rate"):
            if kw.get(key) == "ramp":
                base = (plausibility.DEFAULT_SPEED if key == "speed"
                        else plausibility.DEFAULT_TURN_RATE)
                kw[key] = tuple(base * (0.2 + 0.8 * k / max(n - 1, 1)) for k in range(n))
    else:
        def one(top: float) -> float | tuple[float, ...]:
            if rng.random() < 0.5:
                return float(rng.uniform(0.1, 1.5) * top)
            return tuple(float(v) for v in rng.uniform(0.1, 1.5, n) * top)

        kw = {"speed": one(plausibility.DEFAULT_SPEED),
              "turn_rate": one(plausibility.DEFAULT_TURN_RATE),
              "position_slack": float(rng.uniform(0.001, 0.05)),
              "turn_slack": float(rng.uniform(0.001, 0.1)),
              "acceleration": float(rng.uniform(10, 1000)),
              "angular_acceleration": float(rng.uniform(50, 5000)),
              "confirm": int(rng.integers(1, 5)),
              "gap": float(rng.uniform(0.05, 0.5)),
              "flip_turn": float(rng.uniform(0.05, 0.8)),
              "flip_jump": float(rng.uniform(0.01, 0.2))}
    kw["flip_check"] = bool(rng.random() < 0.7)
    return plausibility.PlausibilityLimits(**kw)


def _layout(rng: np.random.Generator, a: np.ndarray) -> np.ndarray:
    """``a`` as a driver may hand it: C order, Fortran order, a strided view, read-only."""
    pick = rng.integers(4)
    a = a.copy()
    if pick == 1:
        return np.asfortranarray(a)
    if pick == 2:
        wide = np.zeros((a.shape[0], 2 * a.shape[1]))
        wide[:, ::2] = a
        return wide[:, ::2]
    if pick == 3:
        a.flags.writeable = False
    return a


#: frames per stream: at 150 the twelve streams of every shape reach each line-to-line
#: step of ``drivers/plausibility.py`` (the kernel's and the numpy path's) that 300 did
#: (measured with a line tracer and the kernel's ``py_func``), both memory layouts, the
#: sign-flip test on and off, some sensors lost and none
FRAMES = 150


@pytest.mark.parametrize("shape", sorted(SHAPES))
def test_the_kernel_decides_and_holds_as_the_numpy_path(shape, monkeypatch):
    n, has_position, period_ns = SHAPES[shape]
    answers_total = {1: 0, 0: 0, -1: 0, -2: 0}
    rejected = 0
    for seed in range(12):
        rng = np.random.default_rng(1000 * seed + n)
        limits = _random_limits(rng, n)
        compiled, numpy_path = _stages(limits, monkeypatch)
        answers = _counting(compiled)
        kernel_taken = 0
        faults = (0.0, 0.5, 1.0, 3.0)[seed % 4]
        period = int(period_ns * rng.uniform(0.5, 2.0))
        if seed % 2 == 0:
            frames = _steady_stream(rng, n, has_position, period, FRAMES)
        else:
            frames = stream(n, has_position, period, FRAMES, seed, faults, limits)
        decided: list[bool] = []  # the numpy path's usual-frame tests
        steady = numpy_path._check_steady

        def recording(pos, quat, t, rt, steady=steady, decided=decided):
            done = steady(pos, quat, t, rt)
            decided.append(done)
            return done

        numpy_path._check_steady = recording
        stream_name = f"{shape}/seed {seed}/{limits}"
        for k, (p, q, valid, t_ns) in enumerate(frames):
            if k == FRAMES // 2 and seed % 2:  # a new session mid-stream
                compiled.reset()
                numpy_path.reset()
            if faults:
                _flip_some(rng, p, q)
            if rng.random() < 0.02:  # a far jump of one sensor
                i = int(rng.integers(n))
                p[i] += rng.normal(scale=0.5, size=3)
                q[i] = np.roll(q[i], 1)
            p, q = _layout(rng, p), _layout(rng, q)
            fa = SensorFrame("d", k, p, q, valid.copy(), t_ns, has_position=has_position)
            fb = SensorFrame("d", k, p, q, valid.copy(), t_ns, has_position=has_position)
            where = f"{stream_name}, frame {k}"
            calls = answers[1] + answers[0]
            assert numpy_path.check(fa) == compiled.check(fb), where
            # the kernel ran where the numpy path's usual-frame test ran, and said the same
            if answers[1] + answers[0] > calls:
                assert answers[1] + answers[0] == calls + 1, where
                assert len(decided) == calls + 1, where
                assert decided[-1] == (answers[1] > kernel_taken), where
            else:
                assert len(decided) == calls, where
            kernel_taken = answers[1]
            assert_same(fa.valid, fb.valid, where)
            _compare(numpy_path, compiled, where)
        rejected += compiled.rejected
        for key, count in answers.items():
            answers_total[key] += count
    print(shape, answers_total, rejected)
    # the streams reach both of the kernel's answers, and rejections on the general path
    assert answers_total[1] > 300, answers_total
    assert answers_total[0] > 5, answers_total
    assert answers_total[-1] == 0
    assert rejected > 0


def test_the_kernel_writes_only_when_every_reading_passes(monkeypatch):
    """Called directly: one masked reading beyond its bound (or NaN) and nothing is
    written; all within, the masked sensors' rates and references exactly (the turn
    rates to ``JIT_RTOL``), the others' untouched, whatever their readings."""
    monkeypatch.delenv(jit.ENV, raising=False)
    kernel = plausibility._steady_kernel.compiled()
    limits = plausibility.PlausibilityLimits()
    consts = np.array([limits.angular_acceleration / 2, limits.acceleration / 2,
                       limits.turn_slack, limits.position_slack, limits.flip_turn,
                       limits.flip_jump])
    dt = 1 / 64
    rng = np.random.default_rng(3)
    for trial in range(300):
        n = int(rng.integers(1, 13))
        ref_q = rng.normal(size=(n, 4))
        ref_q /= np.linalg.norm(ref_q, axis=1, keepdims=True)
        ref_p = rng.normal(size=(n, 3))
        quat = ref_q + rng.normal(scale=0.002, size=(n, 4))
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        pos = ref_p + rng.normal(scale=0.002, size=(n, 3))
        rates = np.where(rng.random((2, n)) < 0.3, np.inf, rng.uniform(0, 5, (2, n)))
        caps = np.empty((2, n))
        caps[0], caps[1] = limits.turn_rate, limits.speed
        mask = rng.random(n) < 0.7
        bad = int(rng.integers(n))
        mask[bad] = True
        if not mask.all():  # readings outside the mask are not looked at
            pos[~mask] = 50.0
            quat[~mask] = np.nan
        rows = 2 if trial % 4 else 1
        outcome = trial % 3  # 0: all within; 1: a position far; 2: an orientation NaN
        if outcome == 1:
            pos[bad] += 1.0
        elif outcome == 2:
            quat[bad, 0] = np.nan
        got_q, got_p, got_rates = ref_q.copy(), ref_p.copy(), rates.copy()
        # a frame whose valid flags are not the mask: -2, nothing written
        other = mask.copy()
        other[int(rng.integers(n))] ^= True
        assert kernel(quat, pos if rows == 2 else quat, rows, got_q, got_p, got_rates,
                      caps, consts, mask, other, dt, dt) == -2, trial
        np.testing.assert_array_equal(got_q, ref_q)
        np.testing.assert_array_equal(got_rates, rates)
        done = kernel(quat, pos if rows == 2 else quat, rows, got_q, got_p, got_rates,
                      caps, consts, mask, mask.copy(), dt, dt)
        if outcome == 2 or (outcome == 1 and rows == 2):
            assert done == 0, trial
            np.testing.assert_array_equal(got_q, ref_q)
            np.testing.assert_array_equal(got_p, ref_p)
            np.testing.assert_array_equal(got_rates, rates)
            continue
        assert done == 1, trial
        np.testing.assert_array_equal(got_q[mask], quat[mask])
        np.testing.assert_array_equal(got_q[~mask], ref_q[~mask])
        np.testing.assert_array_equal(got_rates[:, ~mask], rates[:, ~mask])
        if rows == 2:
            np.testing.assert_array_equal(got_p[mask], pos[mask])
            want_v = plausibility._distance(pos, ref_p) / dt
            np.testing.assert_array_equal(got_rates[1, mask], want_v[mask])
        else:
            np.testing.assert_array_equal(got_p, ref_p)
            np.testing.assert_array_equal(got_rates[1], rates[1])
        np.testing.assert_array_equal(got_p[~mask], ref_p[~mask])
        want_w = plausibility._angle(quat, ref_q) / dt
        np.testing.assert_allclose(got_rates[0, mask], want_w[mask], rtol=JIT_RTOL, atol=0)


def test_a_frame_of_other_shapes_goes_the_numpy_way(monkeypatch):
    """An orientation array that is not (sensors, 4): the kernel declines (-1) and the
    numpy path decides the frame, as it does with JIT off (here: numpy's error)."""
    limits = plausibility.PlausibilityLimits()
    compiled, numpy_path = _stages(limits, monkeypatch)
    answers = _counting(compiled)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (4, 1))
    p = np.zeros((4, 3))
    for k in range(3):
        for stage in (compiled, numpy_path):
            stage.check(SensorFrame("d", k, p.copy(), q.copy(), np.ones(4, bool),
                                    10**9 + k * 15_625_000))
    assert compiled._steady and numpy_path._steady
    bad = SensorFrame("d", 3, p.copy(), q[:, :3].copy(), np.ones(4, bool),
                      10**9 + 3 * 15_625_000)
    errors = []
    for stage in (numpy_path, compiled):
        with pytest.raises(ValueError) as caught:
            stage.check(dataclasses.replace(bad, valid=bad.valid.copy()))
        errors.append(str(caught.value))
    assert errors[0] == errors[1]
    assert answers[-1] == 1


def test_the_kernel_is_built_with_the_stage_not_per_frame(monkeypatch):
    monkeypatch.delenv(jit.ENV, raising=False)
    stage = plausibility.PlausibilityFilter(plausibility.PlausibilityLimits(),
                                            FaultCounter("d"), "d")
    assert stage._kernel is not None

    def refuse():
        raise AssertionError("a frame built the kernel")

    monkeypatch.setattr(plausibility._steady_kernel, "compiled", refuse)
    answers = _counting(stage)
    frames = _steady_stream(np.random.default_rng(2), 12, True, 15_625_000, 100)
    for k, (p, q, valid, t_ns) in enumerate(frames):
        stage.check(SensorFrame("d", k, p, q, valid, t_ns))
        if k == 50:
            stage.reset()
    assert answers[1] > 60
    # a disabled stage checks nothing: no kernel
    off = plausibility.PlausibilityLimits(enabled=False)
    assert plausibility.PlausibilityFilter(off, FaultCounter("d"), "d")._kernel is None


_PROBE = """
import sys
import numpy as np
from mocapd.drivers import plausibility
from mocapd.drivers.frame import SensorFrame
from mocapd.faults import FaultCounter
stage = plausibility.PlausibilityFilter(plausibility.PlausibilityLimits(), FaultCounter("d"))
q = np.tile([1.0, 0.0, 0.0, 0.0], (4, 1))
for k in range(20):
    stage.check(SensorFrame("d", k, np.zeros((4, 3)), q, np.ones(4, bool), k * 15_625_000))
print(stage._kernel is not None, stage._steady, "numba" in sys.modules)
"""


def test_a_process_with_the_switch_off_runs_the_numpy_path_without_numba():
    assert run_python(_PROBE, **{jit.ENV: "0"}) == "False True False"


def test_a_process_with_the_switch_on_runs_the_kernel():
    assert run_python(_PROBE) == "True True True"
