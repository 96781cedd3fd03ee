"""The plausibility stage's fast path decides exactly as the implementation before it.

``reference_plausibility`` is a frozen copy of ``mocapd.drivers.plausibility`` before
the fast path (issue 12). Both run side by side over random and fault-injected streams
of every family's frame shape (the single-word sign-flip test, which came later, off);
every frame's flags and rejection count, every counter
and every held value (references, rates, candidates, clocks) must be identical, bit for
bit; with the compiled kernel of the usual frame (JIT on, ``mocapd.jit``) the turn rates
to ``JIT_RTOL`` (its arc cosine is not numpy's: see ``plausibility._steady_kernel``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import reference_plausibility as ref

from mocapd.drivers import plausibility as new
from mocapd.drivers.frame import SensorFrame
from mocapd.faults import FaultCounter

#: (sensors, has_position, frame period ns): Flock / LIBERTY, FASTRAK, Hydra, Xsens MTi
SHAPES = {
    "flock-12": (12, True, 15_625_000),
    "liberty-12": (12, True, 4_166_667),
    "fastrak-4": (4, True, 33_333_333),
    "hydra-2": (2, True, 4_000_000),
    "xsens-12": (12, False, 20_000_000),
    "single": (1, True, 10_000_000),
}

LIMITS = {
    "defaults": {},
    "per-sensor": {"speed": "ramp", "turn_rate": "ramp"},
    "tight": {"speed": 2.0, "turn_rate": 5.0, "position_slack": 0.002,
              "turn_slack": 0.005, "acceleration": 50.0, "angular_acceleration": 200.0,
              "confirm": 2, "gap": 0.08},
}

STATE = ("_have", "_ref_p", "_ref_q", "_ref_w", "_ref_v", "_cand_n", "_cand_t",
         "_cand_p", "_cand_q")

#: how close the turn rates written by the compiled kernel are to the numpy path's
#: (relative; the numpy path's are compared bit for bit)
JIT_RTOL = 1e-12
#: the held arrays that hold turn rates
TURN_RATES = ("_ref_w", "_rates")


def identical(want, got) -> bool:
    """Whether ``want`` and ``got`` are arrays of one dtype and shape holding the same
    bytes: then ``assert_array_equal`` and ``assert_allclose`` pass, so the comparisons
    below take that answer without their cost (tens of microseconds each, thousands of
    times a test); anything else gets the full comparison and its message."""
    return (isinstance(want, np.ndarray) and isinstance(got, np.ndarray)
            and want.dtype == got.dtype and want.shape == got.shape
            and want.tobytes() == got.tobytes())


def assert_same(want, got, err_msg: str = "") -> None:
    """``np.testing.assert_array_equal(want, got)`` (see :func:`identical`)."""
    if not identical(want, got):
        np.testing.assert_array_equal(want, got, err_msg=err_msg)


def same_held(want: np.ndarray, got: np.ndarray, key: str, compiled: bool,
              where: str) -> None:
    """``got`` (the stage under test's ``key``) is ``want``: bit for bit, the turn
    rates of a stage with the compiled kernel (``compiled``) to ``JIT_RTOL``."""
    if identical(want, got):
        return
    if compiled and key in TURN_RATES:
        np.testing.assert_allclose(got, want, rtol=JIT_RTOL, atol=0,
                                   err_msg=f"{where}: {key}")
    else:
        np.testing.assert_array_equal(want, got, err_msg=f"{where}: {key}")


def limits(module, kind: str, n: int):
    kw = dict(LIMITS[kind])
    for key in ("speed", "turn_rate"):
        if kw.get(key) == "ramp":
            base = new.DEFAULT_SPEED if key == "speed" else new.DEFAULT_TURN_RATE
            kw[key] = tuple(base * (0.2 + 0.8 * k / max(n - 1, 1)) for k in range(n))
    if module is new:  # the sign-flip test came after the reference: off to compare
        kw["flip_check"] = False
    return module.PlausibilityLimits(**kw)


def unit(q: np.ndarray) -> np.ndarray:
    return q / np.sqrt(np.add.reduce(q * q, axis=1))[:, None]


def stream(n: int, has_position: bool, period_ns: int, frames: int, seed: int,
           faults: float, limits=None):
    """Frames of ``n`` sensors: random walks of random speed (some near the limits),
    spikes, sustained jumps, lost readings, NaN readings, bursts of frames sharing a
    receive time, late reads and gaps; ``faults`` scales how often."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-1, 1, (n, 3))
    quat = unit(rng.normal(size=(n, 4)))
    top_v = np.broadcast_to(limits.speed if limits else new.DEFAULT_SPEED, (n,))
    top_w = np.broadcast_to(limits.turn_rate if limits else new.DEFAULT_TURN_RATE, (n,))
    # some still, some slow, some near the limits (their bounds decide)
    speed = rng.choice([0.0, 0.03, 0.3, 0.97], size=n) * top_v          # m/s
    turn = rng.choice([0.0, 0.05, 0.4, 0.98], size=n) * top_w           # rad/s
    heading = rng.normal(size=(n, 3))
    dead = np.zeros(n, bool)  # sensors lost for a stretch of frames (occluded, unplugged)
    t_ns = 10**9
    k = 0
    while k < frames:
        burst = rng.integers(2, 6) if rng.random() < 0.05 * faults else 1
        late = rng.random()
        if late < 0.01 * faults:
            t_ns += int(rng.uniform(0.1, 0.5) * 1e9)           # a gap: warm-up again
        elif late < 0.05 * faults:
            t_ns += int(rng.uniform(1, 4) * period_ns)
        t_ns += period_ns * burst + int(rng.normal(0, period_ns * 0.05))
        if k % 60 == 0 and n > 1:
            dead = rng.random(n) < 0.2 * min(faults, 1.0)
        for _ in range(burst):
            dt = period_ns / 1e9
            heading = heading + rng.normal(0, 0.1, (n, 3))
            heading /= np.sqrt(np.add.reduce(heading * heading, axis=1))[:, None]
            pos = pos + heading * (speed * dt * rng.uniform(0.97, 1.01, n))[:, None]
            axis = rng.normal(size=(n, 3))
            axis /= np.sqrt(np.add.reduce(axis * axis, axis=1))[:, None]
            half = turn * dt * rng.uniform(0.97, 1.01, n) / 2
            step = np.concatenate([np.cos(half)[:, None], axis * np.sin(half)[:, None]], 1)
            w1, v1 = quat[:, :1], quat[:, 1:]
            w2, v2 = step[:, :1], step[:, 1:]
            quat = unit(np.concatenate([w1 * w2 - np.sum(v1 * v2, 1, keepdims=True),
                                        w1 * v2 + w2 * v1 + np.cross(v1, v2)], 1))
            p, q = pos.copy(), quat.copy()
            valid = np.ones(n, bool)
            roll = rng.random(n)
            spike = roll < 0.03 * faults
            p[spike] += rng.normal(0, 0.5, (int(spike.sum()), 3))
            q[spike] = unit(rng.normal(size=(int(spike.sum()), 4)))
            jump = (roll >= 0.03 * faults) & (roll < 0.04 * faults)  # the sensor moved
            pos[jump] += rng.normal(0, 0.4, (int(jump.sum()), 3))
            quat[jump] = unit(rng.normal(size=(int(jump.sum()), 4)))
            p[jump], q[jump] = pos[jump], quat[jump]
            valid[(roll >= 0.04 * faults) & (roll < 0.08 * faults)] = False
            valid[dead] = False
            bad = (roll >= 0.08 * faults) & (roll < 0.085 * faults)
            p[bad] = np.nan
            q[bad, 0] = np.nan
            if not has_position:
                p[:] = np.nan
            yield p, q, valid, t_ns
            k += 1


def compare(a, b, where: str) -> None:
    for key in STATE:
        same_held(getattr(a, key), getattr(b, key), key, b._kernel is not None, where)
    times = {"_ref_t": "_steady_t", "_ref_rt": "_steady_rt", "_seen_t": "_steady_t"}
    for key, scalar in times.items():
        held = getattr(b, key)
        if b._steady:  # the arrays are written when the fast path is left
            held = np.where(b._mask, getattr(b, scalar), held)
        assert_same(getattr(a, key), held, f"{where}: {key}")
    assert (a._t, a._rates_t, a.period, a.rejected) == (b._t, b._rates_t, b.period,
                                                        b.rejected), where
    assert a.faults["implausible"] == b.faults["implausible"], where


def run_side_by_side(shape: str, kind: str, seed: int, faults: float,
                     frames: int = 400) -> dict[str, int]:
    n, has_position, period_ns = SHAPES[shape]
    a = ref.PlausibilityFilter(limits(ref, kind, n), FaultCounter("d"), "d")
    b = new.PlausibilityFilter(limits(new, kind, n), FaultCounter("d"), "d")
    seen = {"fast": 0, "fast, some lost": 0, "rejected": 0, "confirmed": 0}
    for k, (p, q, valid, t_ns) in enumerate(stream(n, has_position, period_ns, frames,
                                                   seed, faults, a.limits)):
        if k == frames // 2:  # a new session mid-stream
            a.reset()
            b.reset()
        fa = SensorFrame("d", k, p.copy(), q.copy(), valid.copy(), t_ns,
                         has_position=has_position)
        fb = SensorFrame("d", k, p.copy(), q.copy(), valid.copy(), t_ns,
                         has_position=has_position)
        fast = b._steady
        before = a._cand_n.copy() if a._n == n else np.zeros(n, np.int64)
        ra, rb = a.apply([fa])[0], b.apply([fb])[0]
        where = f"{shape}/{kind}/seed {seed}, frame {k}"
        assert_same(ra.valid, rb.valid, where)
        compare(a, b, where)
        seen["fast"] += fast and b._steady
        seen["fast, some lost"] += fast and b._steady and not valid.all()
        # a run of rejected readings long enough to confirm, now accepted
        seen["confirmed"] += int(np.sum((before >= a.limits.confirm - 1)
                                        & (a._cand_n == 0) & ra.valid))
    seen["rejected"] = a.rejected
    return seen


@pytest.mark.parametrize("kind", sorted(LIMITS))
@pytest.mark.parametrize("shape", sorted(SHAPES))
def test_fast_path_decides_and_holds_exactly_as_before(shape, kind):
    totals = {"fast": 0, "fast, some lost": 0, "rejected": 0, "confirmed": 0}
    for seed, faults in ((0, 0.0), (1, 1.0), (2, 3.0)):
        for key, value in run_side_by_side(shape, kind, seed, faults).items():
            totals[key] += value
    print(shape, kind, totals)
    # The streams reach every branch the comparison is meant to cover.
    assert totals["fast"] > 50
    assert totals["fast, some lost"] > 20 or shape == "single"
    assert totals["rejected"] > 0
    assert totals["confirmed"] > 0 or shape == "single"


def test_sensor_count_change_and_disabled_stage_match():
    a = ref.PlausibilityFilter(ref.PlausibilityLimits(), FaultCounter("d"), "d")
    b = new.PlausibilityFilter(new.PlausibilityLimits(flip_check=False), FaultCounter("d"),
                               "d")
    for shape, seed in (("flock-12", 5), ("fastrak-4", 6), ("flock-12", 7)):
        n, has_position, period_ns = SHAPES[shape]
        for k, (p, q, valid, t_ns) in enumerate(stream(n, has_position, period_ns, 80,
                                                       seed, 1.0)):
            t_ns += seed * 10**10
            fa = SensorFrame("d", k, p.copy(), q.copy(), valid.copy(), t_ns)
            fb = SensorFrame("d", k, p.copy(), q.copy(), valid.copy(), t_ns)
            assert a.check(fa) == b.check(fb)
            np.testing.assert_array_equal(fa.valid, fb.valid)
            compare(a, b, f"{shape} frame {k}")
    off = dataclasses.replace(new.PlausibilityLimits(), enabled=False)
    stage = new.PlausibilityFilter(off, FaultCounter("d"), "d")
    f = SensorFrame("d", 0, np.full((2, 3), 50.0), np.tile([1.0, 0, 0, 0], (2, 1)),
                    np.ones(2, bool), 0)
    assert stage.check(f) == 0 and f.valid.all()
