"""The optimised live-mocap frame against a frozen copy of the code it replaced.

``reference_solver``, ``reference_time_alignment`` and ``reference_live_mocap`` (this
folder) are the per-frame code as it was before the call-count work of issue 12. The
solver, the time alignment and the whole action must give the same joint angles (within
1e-12 rad), the same Global Motion, flags and sample times, over random poses, arbitrary
orientations, branch ties, lost, stale and returning sensors, staggered and repeated
sample times, every alignment mode and smoothing.
"""

import numpy as np
import pytest
import reference_live_mocap
import reference_solver
import reference_time_alignment

from mocapd.animation.agent import Agent
from mocapd.animation.kinematics import forward_kinematics
from mocapd.drivers.frame import SensorFrame
from mocapd.evaluation.segment_poses import segment_poses
from mocapd.mocap.placement import load_profile
from mocapd.mocap.solver import OrientationSolver
from mocapd.mocap.time_alignment import TimeAligner
from mocapd.rotations import quat_multiply, quat_normalize, quat_to_matrix, rotvec_to_matrix

SEGMENTS = load_profile("default-12").segments
ATOL = 1e-12


def _random_poses(skeleton, rng, n):
    lim = skeleton.dof_limits
    dof = rng.uniform(lim[:, 0], lim[:, 1], (n, len(lim)))
    dof[1::2] = dof[0::2] + rng.normal(0.0, 0.02, dof[0::2].shape)   # small steps too
    return np.clip(dof, lim[:, 0], lim[:, 1])


def _same_solve(new, old, rot, gm_rot=None, free=None, held=None):
    got = new.solve(rot, gm_rot, free, held)
    want = old.solve(rot, gm_rot, free, held)
    np.testing.assert_allclose(got, want, rtol=0.0, atol=ATOL)
    np.testing.assert_array_equal(new.refused_now, old.refused_now)
    assert new.refused == old.refused


@pytest.mark.parametrize("location", ["pelvis", None])
@pytest.mark.parametrize("max_step", [None, np.radians(45.0)])
def test_solver_equals_the_reference_on_poses_and_orientations(skeleton, location, max_step):
    rng = np.random.default_rng(21)
    new = OrientationSolver(skeleton, SEGMENTS, location_segment=location, max_step=max_step,
                             lock_resolution=0.0)
    old = reference_solver.OrientationSolver(skeleton, SEGMENTS, location_segment=location,
                                             max_step=max_step)
    gm = skeleton.rest_gm.copy()
    for k, dof in enumerate(_random_poses(skeleton, rng, 160)):
        gm[:3, :3] = rotvec_to_matrix(rng.normal(0.0, 1.0, 3))
        rot = forward_kinematics(skeleton, dof, gm)[new.nodes, :3, :3]
        if k % 4 == 3:                       # orientations no posture explains
            v = rng.normal(size=(len(SEGMENTS), 3))
            v *= (rng.uniform(0.0, 2.5, len(SEGMENTS)) / np.linalg.norm(v, axis=1))[:, None]
            rot = rotvec_to_matrix(v)
        held = free = None
        if k % 5 >= 3:                       # some sensors held: their own slots free
            held = rng.uniform(size=len(SEGMENTS)) < 0.25
            free = new.touch[held].any(axis=0)
        _same_solve(new, old, rot, gm[:3, :3], free, held)
        if k % 7 == 0:                       # the same input again
            _same_solve(new, old, rot, gm[:3, :3], free, held)


def test_solver_equals_the_reference_through_branch_ties_and_gimbal_lock(skeleton):
    new = OrientationSolver(skeleton, SEGMENTS, max_step=np.radians(45.0), lock_resolution=0.0)
    old = reference_solver.OrientationSolver(skeleton, SEGMENTS, max_step=np.radians(45.0))
    index = [skeleton.dof_index(f"l_shoulder_{axis}")
             for axis in ("flexion", "abduction", "medial_rotation")]
    held = np.zeros(len(SEGMENTS), dtype=bool)
    held[SEGMENTS.index("thorax")] = True
    for k, (rotation, abduction) in enumerate(zip(np.linspace(70.0, 90.0, 21),
                                                  np.linspace(85.0, 95.0, 21), strict=True)):
        for angles in ([-30.0, 150.0, rotation], [5.0, abduction, -17.0]):
            dof = skeleton.rest_dof.copy()
            dof[index] = np.radians(angles)
            dof[skeleton.dof_index("thoracic_lower_rotation")] = np.radians(0.7 * k)
            rot = forward_kinematics(skeleton, dof, skeleton.rest_gm)[new.nodes, :3, :3]
            _same_solve(new, old, rot, held=held if k % 3 == 1 else None)


def test_solver_generic_paths_equal_the_reference(skeleton):
    """The paths for skeletons the index plans do not fit (axes that are not signed x, y,
    z; limits beyond [-pi, pi]; multijoint items not first) give the same angles."""
    rng = np.random.default_rng(25)
    new = OrientationSolver(skeleton, SEGMENTS, max_step=np.radians(45.0), lock_resolution=0.0)
    new._tb_take = None
    new._clamp_centre = None
    new._split_plan = None
    old = reference_solver.OrientationSolver(skeleton, SEGMENTS, max_step=np.radians(45.0))
    for dof in _random_poses(skeleton, rng, 80):
        rot = forward_kinematics(skeleton, dof, skeleton.rest_gm)[new.nodes, :3, :3]
        _same_solve(new, old, rot)


def test_solver_outputs_stay_the_callers_through_holds_and_limit_changes(skeleton):
    """The solver writes into buffers of its own (double-buffered angles, the raw values'
    reference): what it returns, or writes into ``out``, stays the caller's, through
    holds, repeated inputs and the limit switched off and on while joints are held."""
    rng = np.random.default_rng(26)
    new = OrientationSolver(skeleton, SEGMENTS, max_step=np.radians(45.0), lock_resolution=0.0)
    old = reference_solver.OrientationSolver(skeleton, SEGMENTS, max_step=np.radians(45.0))
    dest = np.full(len(new.scope_dof), np.nan)
    kept = []
    held_frames = 0
    for k, dof in enumerate(_random_poses(skeleton, rng, 160)):
        if k % 17 == 5:
            new.max_step = old.max_step = 0.0
        elif k % 17 == 8:
            new.max_step = old.max_step = np.radians(45.0)
        rot = forward_kinematics(skeleton, dof, skeleton.rest_gm)[new.nodes, :3, :3]
        for _ in range(1 + (k % 3 == 0)):            # now and then the same input again
            if k % 2:
                got = new.solve(rot, out=dest)
                assert got is dest
                got = got.copy()
            else:
                got = new.solve(rot)
            want = old.solve(rot)
            np.testing.assert_allclose(got, want, rtol=0.0, atol=ATOL)
            np.testing.assert_array_equal(new.refused_now, old.refused_now)
            assert new.refused == old.refused
            held_frames += bool(old.refused_now.any())
            kept.append((got, want))
    for got, want in kept:
        np.testing.assert_allclose(got, want, rtol=0.0, atol=ATOL)
    assert held_frames > 10


def test_solver_equals_the_reference_with_three_sharing_joints(skeleton):
    shares = {"lumbar_lower": 1.0, "lumbar_upper": 1.0, "thoracic_lower": 1.0,
              "thoracic_upper": 0.0}
    segments = ["pelvis", "thorax", "head", "l_upper_arm"]
    new = OrientationSolver(skeleton, segments, shares, lock_resolution=0.0)
    old = reference_solver.OrientationSolver(skeleton, segments, shares)
    rng = np.random.default_rng(22)
    for dof in _random_poses(skeleton, rng, 60):
        rot = forward_kinematics(skeleton, dof, skeleton.rest_gm)[new.nodes, :3, :3]
        _same_solve(new, old, rot)


# -- time alignment --------------------------------------------------------------------


def _same_alignment(got, want):
    assert got.target_s == want.target_s
    np.testing.assert_array_equal(got.fresh, want.fresh)
    np.testing.assert_array_equal(got.stale, want.stale)
    np.testing.assert_allclose(got.position, want.position, rtol=0.0, atol=ATOL)
    # the same rotation: a quaternion and its negation are one
    np.testing.assert_allclose(quat_to_matrix(got.orientation),
                               quat_to_matrix(want.orientation), rtol=0.0, atol=ATOL)


@pytest.mark.parametrize("mode", ["interpolate", "predict", "off"])
def test_time_alignment_equals_the_reference(mode):
    rng = np.random.default_rng(23)
    n = 12
    new = TimeAligner(n, mode=mode)
    old = reference_time_alignment.TimeAligner(n, mode=mode)
    t = 1.0
    q = quat_normalize(rng.normal(size=(n, 4)))
    for k in range(600):
        kind = k % 10
        t += 0.01 if kind != 9 else 0.3           # now and then a gap beyond the bound
        q = quat_normalize(q + rng.normal(0.0, 0.05, q.shape)) * rng.choice([-1.0, 1.0],
                                                                            (n, 1))
        q_in = q * rng.uniform(0.9, 1.1, (n, 1))  # not quite unit, as some devices send
        p = rng.normal(size=(n, 3))
        if k % 13 == 0:
            p[rng.integers(n)] = np.nan           # a sensor without a position
        rows = np.arange(n)
        if kind in (3, 4):                        # some sensors lost
            rows = np.flatnonzero(rng.uniform(size=n) < 0.7)
        if kind == 5:                             # staggered sample times (in turn)
            sample = t - rng.uniform(0.0, 0.03, rows.size)
        elif kind in (6, 7):                      # a repeated frame
            sample = np.full(rows.size, t - 0.01)
        else:
            sample = np.full(rows.size, t)
        if rows.size == n and k % 2:              # a whole device's readings at once
            readings = np.concatenate([p, q_in], axis=1)
            if k % 4 == 1 and np.all(sample == sample[0]):
                new.add_all_readings(float(sample[0]), readings)
            else:
                new.add_readings(sample, readings)
        else:
            new.add(rows, sample, p[rows], q_in[rows])
        old.add(rows, sample, p[rows], q_in[rows])
        valid = np.ones(n, dtype=bool)
        if kind in (3, 4, 8):
            valid[rng.uniform(size=n) < 0.3] = False
        if k % 50 == 0:
            new.bound_s = old.bound_s = float(rng.choice([0.1, 0.02]))
        got = new.align_all() if k % 3 == 0 and valid.all() else new.align(valid)
        _same_alignment(got, old.align(valid))


# -- the whole action ------------------------------------------------------------------


def _pair(skeleton, **params):
    """The action and its reference, calibrated on the same still frames."""
    params = dict(tracker_axes=["+z", "-x", "-y"], tracker_origin=[0.1, 2.0, -1.0],
                  **params)
    out = []
    for make in ("new", "old"):
        agent = Agent(f"perf-{make}", skeleton)
        if make == "new":
            # (carry off: the reference holds lost sensors)
            action = agent.create_action("live-mocap", "live", carry=False, **params)
        else:
            action = agent.add_action(reference_live_mocap.LiveMocapAction(
                "live", skeleton, **params))
        out.append((agent, action))
    return out


def _calibrate_and_start(pairs, pos, quat, valid, first_seq=0):
    """Calibrate each (agent, action) pair's action on a still pose (frames from
    ``first_seq`` on), then start it and update its agent once at t = 0."""
    for _, action in pairs:
        cal = action.calibrate(window_s=0.05)
        k = first_seq
        while cal.result is None:
            action.feed(SensorFrame("tracker", k, pos, quat, valid, int(k * 1e7)))
            k += 1
    for agent, _ in pairs:
        agent.start("live", duration=0.0)
        agent.update(0.0)


def _tracker_frames(skeleton, action, rng, n, shoulder_past_90=True):
    """Tracker-frame readings of a moving performer (the left shoulder abducted past
    90 degrees unless ``shoulder_past_90`` is false)."""
    lim = skeleton.dof_limits
    t = np.arange(n) / 60.0
    dof = np.tile(skeleton.rest_dof, (n, 1))
    for d in range(len(lim)):
        if rng.uniform() < 0.5:
            mid, half = lim[d].mean(), 0.45 * (lim[d, 1] - lim[d, 0])
            dof[:, d] = mid + half * np.sin(rng.uniform(0.5, 3.0) * t + rng.uniform(0, 6))
    if shoulder_past_90:
        dof[:, skeleton.dof_index("l_shoulder_abduction")] = np.radians(90.0 + 30 * np.sin(t))
    gm = np.tile(skeleton.rest_gm, (n, 1, 1))
    gm[:, 2, 3] += 0.3 * t
    pos, quat = segment_poses(skeleton, dof, gm, SEGMENTS)
    align = action.alignment
    r = quat_to_matrix(align.rotation)
    tracker_pos = (pos - align.translation) @ r
    tracker_quat = quat_multiply(align.rotation * [1, -1, -1, -1], quat)
    return tracker_pos, tracker_quat


@pytest.mark.parametrize("params", [{}, {"smoothing": True}, {"align": "predict"},
                                    {"align": "off", "max_joint_step": 0.0}])
def test_action_frames_equal_the_reference(skeleton, params):
    rng = np.random.default_rng(24)
    (agent_n, new), (agent_o, old) = _pair(skeleton, **params)
    pos, quat = _tracker_frames(skeleton, new, rng, 400)
    valid = np.ones(len(SEGMENTS), dtype=bool)
    _calibrate_and_start(((agent_n, new), (agent_o, old)), pos[0], quat[0], valid)
    t_ns = int(1e9)
    for i in range(len(pos)):
        kind = i % 40
        t_ns += int(1e9 / 60) if kind != 39 else int(0.4e9)   # a device stall too
        v = valid.copy()
        if 10 <= kind < 20:                     # one or two sensors lost for a while
            v[[(i // 40) % 12, (i // 40 + 5) % 12][: 1 + (i // 40) % 2]] = False
        if kind == 25:
            v[rng.integers(12)] = False          # a one-frame loss
        sample = None
        if 28 <= kind < 34:                      # stations in turn, a few ms apart
            sample = t_ns - rng.integers(0, 20_000_000, len(SEGMENTS))
        elif 34 <= kind < 38:                    # every station at one time (a Flock's)
            sample = np.full(len(SEGMENTS), t_ns - (kind == 37) * int(1e9 / 60))
        q = quat[i] * rng.choice([-1.0, 1.0], (len(SEGMENTS), 1))
        frame = SensorFrame("tracker", 100 + i, pos[i], q, v, t_ns, sample_ns=sample)
        for action in (new, old):
            action.feed(frame)
        t = t_ns * 1e-9
        repeat = 1 + (kind == 7)                 # the loop runs again without a frame
        for _ in range(repeat):
            for action in (new, old):
                action.execute(t)
            np.testing.assert_allclose(new.scope.values, old.scope.values, rtol=0.0,
                                       atol=ATOL, err_msg=f"frame {i}")
            np.testing.assert_allclose(new.scope.gm, old.scope.gm, rtol=0.0, atol=ATOL)
            assert new.flags == old.flags, i
            assert new.sample_time_ns == old.sample_time_ns
            np.testing.assert_array_equal(new.scope.trajectory._avail_target,
                                          old.scope.trajectory._avail_target)
            t += 0.004


# -- recorded streams: the simulators on the virtual clock -----------------------------


def _recorded_frames(skeleton, family, seconds):
    """The frames a rig of ``family`` gives while the warm-up plays (virtual clock)."""
    from mocapd.evaluation.ground_truth import rig_performer
    from mocapd.evaluation.motions import warm_up
    from mocapd.evaluation.rigs import default_placement, in_process_rig
    from mocapd.simulators.source import TrackSource

    times, dof, gm = warm_up(skeleton, seconds=seconds, still=1.0)
    profile = load_profile(default_placement(family))
    seg_pos, seg_quat = segment_poses(skeleton, dof, gm, profile.segments)
    rig = in_process_rig(family, rig_performer(
        TrackSource(times, seg_pos, seg_quat, loop=False), len(profile.segments), seed=1))
    try:
        clock = rig.step_clock
        clock.go_virtual()
        rig.clock.arm()
        frames = []
        end = float(times[-1])
        while max((len(d.log.times) and d.log.times[-1]) for d in rig.devices) < end:
            clock.advance(0.002)
            for d in rig.devices:
                frames += d.read()
        return rig, profile, frames
    finally:
        rig.stop()


@pytest.mark.parametrize("family", ["fastrak", "xsens-can"])
def test_action_frames_on_recorded_streams_equal_the_reference(skeleton, family):
    """Stations measured in turn on three FASTRAK units (the interpolating aligner),
    MTi nodes on CAN with clocks of their own: the same postures as the reference."""
    from mocapd.evaluation.ground_truth import (
        TRANSMITTER_AXES,
        TRANSMITTER_ORIGIN,
        _device_profile,
    )

    rig, profile, frames = _recorded_frames(skeleton, family, 2.0)
    params = dict(profile=_device_profile(rig, profile),
                  devices=[d.name for d in rig.devices], tracker_axes=TRANSMITTER_AXES,
                  tracker_origin=TRANSMITTER_ORIGIN, shares=rig.shares)
    pair = []
    for make in ("new", "old"):
        agent = Agent(f"perf-{make}", skeleton)
        if make == "new":
            action = agent.create_action("live-mocap", "live", **params)
        else:
            action = agent.add_action(reference_live_mocap.LiveMocapAction(
                "live", skeleton, **params))
        pair.append((agent, action))
    (agent_n, new), (agent_o, old) = pair
    cal = new.calibrate(window_s=0.5, still_deg=0.5, still_mm=3.0)
    start = 0
    while cal.result is None:
        new.feed(frames[start])
        start += 1
        assert start < len(frames), cal.status
    old.set_calibration(cal.result)
    for agent in (agent_n, agent_o):
        agent.start("live", duration=0.0)
    solved = 0
    for frame in frames[start:]:
        for action in (new, old):
            action.feed(frame)
        if frame.device != rig.devices[0].name:
            continue
        t = frame.received_ns * 1e-9
        for action in (new, old):
            action.execute(t)
        solved += 1
        np.testing.assert_allclose(new.scope.values, old.scope.values, rtol=0.0, atol=ATOL)
        np.testing.assert_allclose(new.scope.gm, old.scope.gm, rtol=0.0, atol=ATOL)
        assert new.flags == old.flags
        assert new.sample_time_ns == old.sample_time_ns
    assert solved > 20
