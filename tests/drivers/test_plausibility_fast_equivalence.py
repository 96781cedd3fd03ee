"""The plausibility stage decides exactly as its frozen copy before issue 12's per-frame
savings (``reference_plausibility_fast``), with the single-word sign-flip test on and off.

Both run side by side over the random and fault-injected streams of
``test_plausibility_equivalence`` (every family's frame shape, every limit set, spikes,
sustained jumps, lost and NaN readings, bursts, late reads, gaps, a reset mid-stream,
sign flips): every frame's flags and rejection count, every counter, every held value
and the fast path's own state must be identical, bit for bit (the turn rates to
``JIT_RTOL`` with the compiled kernel: ``test_plausibility_equivalence.same_held``).
"""

from __future__ import annotations

import numpy as np
import pytest
import reference_plausibility_fast as ref
from test_plausibility_equivalence import LIMITS, SHAPES, STATE, assert_same, same_held, stream

from mocapd.drivers import plausibility as new
from mocapd.drivers.frame import SensorFrame
from mocapd.faults import FaultCounter

#: what both implementations hold beyond the per-sensor state, compared as is
HELD = ("_ref_t", "_ref_rt", "_seen_t", "_rates")
SCALARS = ("_t", "_rates_t", "_last_ns", "period", "rejected", "_steady", "_steady_t",
           "_steady_rt", "_mask_bytes")


def _limits(module, kind: str, n: int, flip: bool):
    kw = dict(LIMITS[kind])
    for key in ("speed", "turn_rate"):
        if kw.get(key) == "ramp":
            base = new.DEFAULT_SPEED if key == "speed" else new.DEFAULT_TURN_RATE
            kw[key] = tuple(base * (0.2 + 0.8 * k / max(n - 1, 1)) for k in range(n))
    kw["flip_check"] = flip
    return module.PlausibilityLimits(**kw)


def _flip_some(rng: np.random.Generator, p: np.ndarray, q: np.ndarray) -> None:
    """One word's sign flipped in a reading now and then (what the flip test is for)."""
    if rng.random() < 0.05:
        k = int(rng.integers(len(q)))
        q[k, int(rng.integers(4))] *= -1
    if rng.random() < 0.05:
        k = int(rng.integers(len(p)))
        p[k, int(rng.integers(3))] *= -1


def _compare(a, b, where: str) -> None:
    for key in STATE + HELD:
        same_held(getattr(a, key), getattr(b, key), key, b._kernel is not None, where)
    for key in SCALARS:
        assert getattr(a, key) == getattr(b, key), f"{where}: {key}"
    assert list(a._recent) == list(b._recent), where
    assert a.faults.snapshot() == b.faults.snapshot(), where


@pytest.mark.parametrize("flip", [True, False])
@pytest.mark.parametrize("kind", sorted(LIMITS))
@pytest.mark.parametrize("shape", sorted(SHAPES))
def test_the_stage_decides_and_holds_exactly_as_before(shape, kind, flip):
    n, has_position, period_ns = SHAPES[shape]
    fast = rejected = 0
    for seed, faults in ((0, 0.0), (1, 1.0), (2, 3.0)):
        a = ref.PlausibilityFilter(_limits(ref, kind, n, flip), FaultCounter("d"), "d")
        b = new.PlausibilityFilter(_limits(new, kind, n, flip), FaultCounter("d"), "d")
        rng = np.random.default_rng(100 + seed)
        frames = stream(n, has_position, period_ns, 400, seed, faults, a.limits)
        for k, (p, q, valid, t_ns) in enumerate(frames):
            if k == 200:  # a new session mid-stream
                a.reset()
                b.reset()
            if faults:
                _flip_some(rng, p, q)
            fa = SensorFrame("d", k, p.copy(), q.copy(), valid.copy(), t_ns,
                             has_position=has_position)
            fb = SensorFrame("d", k, p.copy(), q.copy(), valid.copy(), t_ns,
                             has_position=has_position)
            was_fast = b._steady
            assert a.apply([fa]) == [fa] and b.apply([fb]) == [fb]
            where = f"{shape}/{kind}/flip {flip}/seed {seed}, frame {k}"
            assert_same(fa.valid, fb.valid, where)
            _compare(a, b, where)
            fast += was_fast and b._steady
        rejected += b.rejected
    assert fast > 50  # the fast path ran
    assert rejected > 0


def test_a_stage_of_other_sensor_counts_and_a_disabled_one_match():
    a = ref.PlausibilityFilter(ref.PlausibilityLimits(), FaultCounter("d"), "d")
    b = new.PlausibilityFilter(new.PlausibilityLimits(), FaultCounter("d"), "d")
    for shape, seed in (("flock-12", 5), ("fastrak-4", 6), ("xsens-12", 8), ("flock-12", 7)):
        n, has_position, period_ns = SHAPES[shape]
        for k, (p, q, valid, t_ns) in enumerate(stream(n, has_position, period_ns, 80,
                                                       seed, 1.0)):
            t_ns += seed * 10**10
            fa = SensorFrame("d", k, p.copy(), q.copy(), valid.copy(), t_ns,
                             has_position=has_position)
            fb = SensorFrame("d", k, p.copy(), q.copy(), valid.copy(), t_ns,
                             has_position=has_position)
            assert a.check(fa) == b.check(fb)
            np.testing.assert_array_equal(fa.valid, fb.valid)
            _compare(a, b, f"{shape} frame {k}")
    off = new.PlausibilityLimits(enabled=False)
    stage = new.PlausibilityFilter(off, FaultCounter("d"), "d")
    f = SensorFrame("d", 0, np.full((2, 3), 50.0), np.tile([1.0, 0, 0, 0], (2, 1)),
                    np.ones(2, bool), 0)
    assert stage.check(f) == 0 and f.valid.all()


def test_half_an_acceleration_times_a_time_is_the_product_halved_bit_for_bit():
    # the fast path's bound takes ``(a / 2) * since`` for ``a * since / 2``
    rng = np.random.default_rng(4)
    acc = np.concatenate([rng.uniform(0, 5000, 20000), 10.0 ** rng.uniform(-30, 30, 20000),
                          [new.DEFAULT_ACCELERATION, new.DEFAULT_ANGULAR_ACCELERATION]])
    since = np.concatenate([rng.uniform(0, 0.2, 20000), 10.0 ** rng.uniform(-12, 3, 20000),
                            [0.0, 0.015625]])
    for s in since[:: 997]:
        np.testing.assert_array_equal(acc / 2 * s, acc * s / 2)
    np.testing.assert_array_equal(acc / 2 * since, acc * since / 2)
