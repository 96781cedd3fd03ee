"""The live-mocap action's per-frame bookkeeping against the frozen reference.

feed() leaves a whole device's usual frame to generate() without marking the device
seen (generate() does, from the pending frame), a frame flushed before generate() (by
the next feed() or by calibrate()) is marked as before, and ``solved_ns`` is an
attribute set with the stamps. Over frames fed twice between evaluations, evaluations
without frames, device stalls past the ``stale`` bound and lost sensors, the values,
flags (stale sensors among them), sample times and stamps must be the reference's.
"""

import numpy as np
import reference_live_mocap
from test_live_mocap_reference_equivalence import _calibrate_and_start, _tracker_frames

from mocapd.animation.agent import Agent
from mocapd.drivers.frame import SensorFrame

ATOL = 1e-12


def _same_stamps(new, old) -> None:
    assert new.solved_ns == new.stamps.get("solved")
    assert new.solved_ns is None or isinstance(new.solved_ns, int)
    assert {k: v for k, v in new.stamps.items() if k != "solved"} == \
        {k: v for k, v in old.stamps.items() if k != "solved"}
    assert (new.stamps["solved"] is None) == (old.stamps["solved"] is None)


def test_frames_stalls_and_flushes_equal_the_reference(skeleton) -> None:
    rng = np.random.default_rng(31)
    params = dict(tracker_axes=["+z", "-x", "-y"], tracker_origin=[0.1, 2.0, -1.0],
                  stale=0.1)
    agent_n = Agent("glue-new", skeleton)
    new = agent_n.create_action("live-mocap", "live", carry=False, **params)
    agent_o = Agent("glue-old", skeleton)
    old = agent_o.add_action(reference_live_mocap.LiveMocapAction("live", skeleton, **params))
    assert new.solved_ns is None
    pos, quat = _tracker_frames(skeleton, new, rng, 300, shoulder_past_90=False)
    valid = np.ones(len(pos[0]), dtype=bool)
    for action in (new, old):   # two frames fed before calibrate(): one may be pending
        action.feed(SensorFrame("tracker", 0, pos[0], quat[0], valid, 1))
        action.feed(SensorFrame("tracker", 1, pos[0], quat[0], valid, 2))
    _calibrate_and_start(((agent_n, new), (agent_o, old)), pos[0], quat[0], valid,
                         first_seq=2)
    _same_stamps(new, old)
    t_ns = int(1e9)
    stale_seen = False
    for i in range(len(pos)):
        kind = i % 30
        t_ns += int(1e9 / 64)
        v = valid.copy()
        if kind == 12:
            v[rng.integers(len(v))] = False          # a one-frame loss
        feeds = 0 if 20 <= kind < 28 else 2 if kind in (3, 9, 15) else 1   # a stall
        for j in range(feeds):
            sample = np.full(len(v), t_ns - (feeds - 1 - j) * 2_000_000)
            frame = SensorFrame("tracker", 1000 + 2 * i + j, pos[i], quat[i], v,
                                t_ns - (feeds - 1 - j) * 1_000_000, sample_ns=sample)
            for action in (new, old):
                action.feed(frame)
        t = t_ns * 1e-9
        for _ in range(1 + (kind == 5)):             # the loop runs again without a frame
            for action in (new, old):
                action.execute(t)
            np.testing.assert_allclose(new.scope.values, old.scope.values, rtol=0.0,
                                       atol=ATOL, err_msg=f"frame {i}")
            np.testing.assert_allclose(new.scope.gm, old.scope.gm, rtol=0.0, atol=ATOL)
            assert new.flags == old.flags, i
            assert new.sample_time_ns == old.sample_time_ns, i
            _same_stamps(new, old)
            t += 0.004
            stale_seen |= len(new.flags.get("lost_sensors", ())) == len(v)
    assert stale_seen   # the stalls did go past the bound (the device's sensors lost)
