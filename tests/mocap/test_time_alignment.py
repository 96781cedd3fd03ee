"""Sensors brought to one time: interpolation at a common time, the staleness bound (a
reading older than it is never combined with fresh ones: held and faded), and the sample
clock that maps a device's clock to the host's."""

import numpy as np
import pytest

from mocapd.drivers.frame import SensorFrame
from mocapd.drivers.sample_clock import SampleClock
from mocapd.mocap.time_alignment import TimeAligner
from mocapd.rotations import quat_multiply, rotvec_to_quat

Z = np.array([0.0, 0.0, 1.0])


def _turn(deg):
    """Orientation after turning ``deg`` degrees about Z."""
    return rotvec_to_quat(np.radians(deg) * Z)


def _angle_deg(q):
    return float(np.degrees(2 * np.arctan2(q[3], q[0])))


def test_sensors_sampled_in_turn_are_interpolated_to_the_oldest_newest_time():
    # Two sensors turning at 100 deg/s, sampled 30 Hz each, 10 ms out of phase.
    aligner = TimeAligner(2)
    for k in range(4):
        for sensor, phase in ((0, 0.0), (1, 0.010)):
            t = k / 30 + phase
            aligner.add(np.array([sensor]), np.array([t]), np.array([[t, 0.0, 0.0]]),
                        _turn(100 * t)[None])
    out = aligner.align(np.ones(2, dtype=bool))
    # The target is sensor 0's newest reading; sensor 1 is interpolated back to it.
    assert out.target_s == pytest.approx(3 / 30)
    assert out.fresh.all() and not out.stale.any()
    for s in range(2):
        assert _angle_deg(out.orientation[s]) == pytest.approx(100 * 3 / 30, abs=1e-3)  # nlerp
        assert out.position[s, 0] == pytest.approx(3 / 30)


def test_prediction_extrapolates_to_the_newest_reading():
    aligner = TimeAligner(2, mode="predict")
    for t in (0.0, 0.02):
        aligner.add(np.array([0]), np.array([t]), np.zeros((1, 3)), _turn(50 * t)[None])
    for t in (0.01, 0.03):
        aligner.add(np.array([1]), np.array([t]), np.zeros((1, 3)), _turn(50 * t)[None])
    out = aligner.align(np.ones(2, dtype=bool))
    assert out.target_s == pytest.approx(0.03)
    assert _angle_deg(out.orientation[0]) == pytest.approx(1.5, abs=1e-3)


def test_off_takes_the_newest_readings_as_they_are():
    aligner = TimeAligner(2, mode="off")
    aligner.add(np.array([0, 1]), np.array([0.0, 0.0]), np.zeros((2, 3)),
                np.stack([_turn(0), _turn(0)]))
    aligner.add(np.array([1]), np.array([0.02]), np.zeros((1, 3)), _turn(2)[None])
    out = aligner.align(np.ones(2, dtype=bool))
    assert _angle_deg(out.orientation[1]) == pytest.approx(2.0)


def test_a_reading_older_than_the_bound_is_left_out_not_combined():
    aligner = TimeAligner(3, bound_s=0.1)
    aligner.add(np.array([0, 1, 2]), np.array([0.0, 0.0, 0.0]), np.zeros((3, 3)),
                np.stack([_turn(0)] * 3))
    for t in (0.1, 0.2, 0.3):  # sensor 2 falls silent
        aligner.add(np.array([0, 1]), np.array([t, t - 0.005]), np.zeros((2, 3)),
                    np.stack([_turn(100 * t), _turn(100 * (t - 0.005))]))
    out = aligner.align(np.ones(3, dtype=bool))
    assert out.stale.tolist() == [False, False, True]
    assert out.fresh.tolist() == [True, True, False]
    # The target is set by the fresh sensors only: the stale one does not drag it back.
    assert out.target_s == pytest.approx(0.295)
    assert _angle_deg(out.orientation[0]) == pytest.approx(29.5, abs=1e-2)


def test_two_readings_further_apart_than_the_bound_are_not_blended():
    aligner = TimeAligner(2, bound_s=0.1)
    aligner.add(np.array([0]), np.array([0.0]), np.zeros((1, 3)), _turn(0)[None])
    aligner.add(np.array([0]), np.array([0.5]), np.zeros((1, 3)), _turn(90)[None])
    aligner.add(np.array([1]), np.array([0.45]), np.zeros((1, 3)), _turn(10)[None])
    aligner.add(np.array([1]), np.array([0.48]), np.zeros((1, 3)), _turn(11)[None])
    out = aligner.align(np.ones(2, dtype=bool))
    # Sensor 0 came back after 0.5 s: its new reading stands alone (no 45-degree blend).
    assert _angle_deg(out.orientation[0]) == pytest.approx(90.0)
    assert out.target_s == pytest.approx(0.48)


def test_interpolation_takes_the_short_way_between_opposite_signs():
    aligner = TimeAligner(2)
    q0, q1 = _turn(170), -_turn(-170)   # 20 degrees apart through 180, sign flipped
    aligner.add(np.array([0]), np.array([0.0]), np.zeros((1, 3)), q0[None])
    aligner.add(np.array([0]), np.array([0.02]), np.zeros((1, 3)), q1[None])
    aligner.add(np.array([1]), np.array([0.01]), np.zeros((1, 3)), _turn(0)[None])
    out = aligner.align(np.ones(2, dtype=bool))
    half = quat_multiply(_turn(180), np.array([1.0, 0.0, 0.0, 0.0]))
    assert abs(float(np.dot(out.orientation[0], half))) == pytest.approx(1.0, abs=1e-9)


def test_live_mocap_holds_and_fades_a_sensor_beyond_the_bound(skeleton):
    from mocapd.animation.agent import Agent
    from mocapd.mocap.calibration import Calibration

    agent = Agent("a", skeleton)
    action = agent.create_action("live-mocap", "live", devices=["t"], align_bound=0.05,
                                 fade=0.2, drive_location=False)
    segments = action.profile.segments
    n = len(segments)
    action.set_calibration(Calibration(segments=list(segments),
                                       offsets=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))))
    agent.start("live", duration=0.0)

    def frame(seq, t, sample_s, angle):
        q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        q[5] = _turn(angle)    # the left forearm turns
        return SensorFrame("t", seq, np.zeros((n, 3)), q, np.ones(n, dtype=bool),
                           received_ns=round(t * 1e9), sample_ns=np.asarray(sample_s))

    elbow = skeleton.joints[[j.name for j in skeleton.joints].index("l_elbow")].dofs
    times = np.zeros(n)
    for k in range(5):
        t = 0.02 * k
        action.feed(frame(k, t, np.round((times + t) * 1e9).astype(np.int64), 20 * k))
        agent.update(t)
    assert "stale_sensors" not in action.flags
    moved = agent.posture.dof[elbow].copy()
    # From now on the forearm's stamps stay 0.2 s behind the others: beyond the bound.
    for k in range(5, 25):
        t = 0.02 * k
        stamps = np.full(n, t)
        stamps[5] = t - 0.2
        action.feed(frame(k, t, np.round(stamps * 1e9).astype(np.int64), 20 * k))
        agent.update(t)
    assert action.flags["stale_sensors"] == ["l_forearm"]
    assert "l_forearm" in action.flags["lost_sensors"]
    # Its joints held the last fresh values, and its weight there faded out (0.3 s
    # since the bound was passed, fade 0.2 s) while the others' stayed.
    slots = np.searchsorted(action.scope.dof, elbow)
    assert np.allclose(action.scope.values[slots], moved)
    availability = action.scope.trajectory.availability
    assert np.allclose(availability[slots], 0.0)
    shoulder = skeleton.joints[[j.name for j in skeleton.joints].index("l_shoulder")].dofs
    assert np.allclose(availability[np.searchsorted(action.scope.dof, shoulder)], 1.0)


def test_sample_clock_takes_the_least_delayed_reading():
    clock = SampleClock()
    rng = np.random.default_rng(3)
    offset = 5_000_000_000
    period = 8_333_333
    errors = []
    for k in range(400):
        device = k * period
        delay = int(rng.uniform(0.2e6, 30e6)) if k % 7 else 200_000  # some read late
        errors.append(clock.stamp(device, offset + device + delay) - (offset + device))
    # Once a promptly read record is in the window, every stamp is within its delay.
    assert max(errors[10:]) <= 200_000 and min(errors) >= 0


def test_sample_clock_restarts_when_records_go_uncounted():
    # A FASTRAK-like clock whose cycle count misses a whole round (4 records lost in a
    # row): every later reading is a round later than the count says.
    rnd = 4 * 8_333_333
    clock = SampleClock(ambiguity_ns=rnd)
    for k in range(100):
        clock.stamp(k * 8_333_333, 10**9 + k * 8_333_333 + 100_000)
    late = [clock.stamp(k * 8_333_333, 10**9 + k * 8_333_333 + rnd + 100_000)
            for k in range(100, 130)]
    assert late[0] < 10**9 + 100 * 8_333_333 + rnd  # at first: the old offset
    assert late[-1] == 10**9 + 129 * 8_333_333 + rnd + 100_000
    assert clock.restarts == 1


def _steady(aligner, frames, lost, rate=100.0, deg_per_s=100.0):
    """Two sensors of one device turning at ``deg_per_s`` and moving 1 m/s along x,
    sensor 1 invalid in the frames ``lost``; the alignment of the last frame."""
    out = None
    for k in range(frames):
        t = k / rate
        valid = np.array([True, k not in lost])
        rows = np.flatnonzero(valid)
        aligner.add(rows, np.full(rows.size, t), np.array([[t, 0.0, 0.0]] * rows.size),
                    np.stack([_turn(deg_per_s * t)] * rows.size))
        out = aligner.align(valid)
    return out


@pytest.mark.parametrize("mode", ["interpolate", "predict"])
@pytest.mark.parametrize("gap", [1, 3])
def test_a_sensor_lost_for_a_short_gap_is_carried_on_its_recent_motion(mode, gap):
    frames = 10
    out = _steady(TimeAligner(2, mode=mode, carry=True), frames,
                  set(range(frames - gap, frames)))
    t = (frames - 1) / 100.0
    assert out.target_s == pytest.approx(t)
    assert out.carried.tolist() == [False, True] and out.any_carried
    assert out.fresh.tolist() == [True, False]
    assert _angle_deg(out.orientation[1]) == pytest.approx(100 * t, abs=0.01)  # nlerp
    assert out.position[1, 0] == pytest.approx(t)
    # back: nothing carried
    aligner = TimeAligner(2, mode=mode, carry=True)
    _steady(aligner, frames, set(range(frames - gap, frames)))
    assert not aligner.align(np.ones(2, dtype=bool)).any_carried
    assert not aligner.align_all().carried.any()


def test_carry_off_beyond_the_bound_or_with_no_valid_sensor_leaves_the_sensor_out():
    frames = 20
    lost = set(range(frames - 3, frames))
    for aligner in (TimeAligner(2), TimeAligner(2, mode="off", carry=True),
                    TimeAligner(2, carry=True, bound_s=0.025)):
        out = _steady(aligner, frames, lost)
        assert not out.any_carried and not out.carried.any()
        # held: its newest reading as it is
        assert out.position[1, 0] == pytest.approx((frames - 4) / 100.0)
    aligner = TimeAligner(2, carry=True)
    _steady(aligner, frames, set())
    out = aligner.align(np.zeros(2, dtype=bool))      # no valid sensor: no reference
    assert not out.any_carried


def test_a_carried_sensor_grows_an_error_of_its_last_reading_at_most_twofold():
    """At 100 Hz a sensor lost for 8 frames: its motion is taken over at least as long
    as the extrapolation, so an error of 1 degree in its last reading stays within 2."""
    aligner = TimeAligner(2, carry=True)
    frames = 20
    for k in range(frames):
        t = k / 100.0
        valid = np.array([True, k < frames - 8])
        rows = np.flatnonzero(valid)
        deg = np.full(rows.size, 100.0 * t)
        if k == frames - 9:
            deg[1] += 1.0                    # the last reading before the gap: 1 deg off
        aligner.add(rows, np.full(rows.size, t), np.zeros((rows.size, 3)),
                    np.stack([_turn(d) for d in deg]))
        out = aligner.align(valid)
    assert out.any_carried
    assert abs(_angle_deg(out.orientation[1]) - 100.0 * (frames - 1) / 100.0) <= 2.0 + 1e-6


def test_a_sensor_whose_last_motion_a_body_cannot_make_is_not_carried():
    """A last reading turned 17 degrees in one 240 Hz frame from a still sensor (a
    quaternion word's sign flipped, within what the plausibility stage lets through),
    then the sensor lost: extrapolating would carry the wrong turn on, so it is held."""
    aligner = TimeAligner(2, carry=True)
    frames = 12
    for k in range(frames):
        t = k / 240.0
        valid = np.array([True, k < frames - 1])
        rows = np.flatnonzero(valid)
        deg = np.zeros(rows.size)
        if k == frames - 2:
            deg[1] = 17.0
        aligner.add(rows, np.full(rows.size, t), np.zeros((rows.size, 3)),
                    np.stack([_turn(d) for d in deg]))
        out = aligner.align(valid)
    assert not out.any_carried
    assert _angle_deg(out.orientation[1]) == pytest.approx(17.0)
