"""The specialised per-frame live-mocap code against the generic routines it replaces.

The fast path (fused quaternion maps, lean quaternion -> matrix, the solver's batched
per-frame code, the cached lost-sensor bookkeeping, the idle availability) must give
what the generic helpers give. References here are the generic helpers of
``mocapd.rotations`` and, for the solver, its previous per-frame implementation written
out plainly on the solver's construction-time tables.
"""

import numpy as np
import pytest

from mocapd.animation.agent import Agent
from mocapd.animation.kinematics import forward_kinematics
from mocapd.animation.weights import WeightTrajectory, cubic_step
from mocapd.drivers.frame import SensorFrame
from mocapd.evaluation.segment_poses import segment_poses
from mocapd.mocap.alignment import TrackerAlignment
from mocapd.mocap.availability import AvailabilityTrajectory
from mocapd.mocap.calibration import Calibration
from mocapd.mocap.one_euro import OneEuroFilter
from mocapd.mocap.placement import load_profile
from mocapd.mocap.solver import (
    _XYZ_COEF,
    OrientationSolver,
    _clamp,
    _log,
    _tait_bryan_xyz,
    _trig_products,
)
from mocapd.rotations import (
    axis_angle_to_matrix,
    matrix_to_rotvec,
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
    quat_to_matrix_batch,
    rotvec_to_matrix,
)

SEGMENTS = load_profile("default-12").segments
EYE = np.eye(3)


def _random_quats(rng, n, unit=True):
    q = rng.normal(size=(n, 4))
    return quat_normalize(q) if unit else q


# -- quaternion maps -----------------------------------------------------------------------


def test_quat_to_matrix_batch_equals_quat_to_matrix_for_any_quaternion():
    rng = np.random.default_rng(1)
    for unit in (True, False):     # the same polynomial, unit or not
        q = _random_quats(rng, 500, unit)
        np.testing.assert_allclose(quat_to_matrix_batch(q), quat_to_matrix(q), atol=1e-12 * (
            1 + np.abs(q).max() ** 2))
        np.testing.assert_allclose(quat_to_matrix_batch(q[:, :, None]), quat_to_matrix(q),
                                   atol=1e-12 * (1 + np.abs(q).max() ** 2))


def test_sensor_to_segment_map_is_alignment_then_offsets():
    rng = np.random.default_rng(2)
    offsets = _random_quats(rng, 12)
    cal = Calibration(segments=[f"s{i}" for i in range(12)], offsets=offsets)
    pre = _random_quats(rng, 1)[0]
    q = _random_quats(rng, 12, unit=False)
    got = np.matmul(cal.sensor_to_segment(pre), q[:, :, None])[:, :, 0]
    want = cal.segment_orientations(quat_multiply(pre, q))
    np.testing.assert_allclose(got, want, atol=1e-12)
    got = np.matmul(cal.sensor_to_segment(), q[:, :, None])[:, :, 0]
    np.testing.assert_allclose(got, cal.segment_orientations(q), atol=1e-12)


def test_alignment_apply_equals_the_generic_transform():
    rng = np.random.default_rng(12)
    align = TrackerAlignment.from_axes(["+z", "-x", "-y"], [0.5, 2.0, -1.0])
    p, q = rng.normal(size=(12, 3)), _random_quats(rng, 12)
    got_p, got_q = align.apply(p, q)
    np.testing.assert_allclose(got_p, p @ quat_to_matrix(align.rotation).T + align.translation,
                               atol=1e-12)
    np.testing.assert_allclose(got_q, quat_multiply(align.rotation, q), atol=1e-12)
    np.testing.assert_allclose(align.apply_position(p[3]), got_p[3], atol=1e-12)


class ReferenceOneEuro:
    """The One Euro filter written out with generic numpy calls."""

    def __init__(self, min_cutoff, beta, quaternion):
        self.min_cutoff, self.beta, self.quaternion = min_cutoff, beta, quaternion
        self.x = self.dx = self.t = None

    @staticmethod
    def alpha(cutoff, dt):
        return 1.0 / (1.0 + 1.0 / (2.0 * np.pi * np.asarray(cutoff)) / dt)

    def __call__(self, x, t, valid):
        if self.x is None or t <= self.t:
            self.x, self.dx, self.t = x.copy(), np.zeros_like(x), t
            return x.copy()
        if self.quaternion:
            x = np.where(np.sum(x * self.x, axis=-1, keepdims=True) < 0, -x, x)
        dt = t - self.t
        dx_hat = self.dx + self.alpha(1.0, dt) * ((x - self.x) / dt - self.dx)
        speed = np.linalg.norm(dx_hat, axis=-1, keepdims=True)
        x_hat = self.x + self.alpha(self.min_cutoff + self.beta * speed, dt) * (x - self.x)
        if self.quaternion:
            x_hat /= np.linalg.norm(x_hat, axis=-1, keepdims=True)
        x_hat[~valid] = x[~valid]
        dx_hat[~valid] = 0.0
        self.x, self.dx, self.t = x_hat, dx_hat, t
        return x_hat.copy()


@pytest.mark.parametrize("quaternion", [False, True])
def test_one_euro_equals_the_plain_filter(quaternion):
    rng = np.random.default_rng(13)
    fast = OneEuroFilter(1.5, 0.5, quaternion=quaternion)
    plain = ReferenceOneEuro(1.5, 0.5, quaternion)
    x = _random_quats(rng, 12) if quaternion else rng.normal(size=(12, 3))
    t = 0.0
    for i in range(300):
        t += 0.01 if i % 50 else -0.02          # now and then time goes back: a restart
        x = x + rng.normal(0.0, 0.05, x.shape)
        if quaternion:
            x = quat_normalize(x) * np.where(rng.uniform(size=(12, 1)) < 0.1, -1.0, 1.0)
        valid = rng.uniform(size=12) < 0.9
        np.testing.assert_allclose(fast(x, t, valid), plain(x, t, valid), atol=1e-12)


# -- solver helpers ------------------------------------------------------------------------


def _compose_xyz(angles):
    return (axis_angle_to_matrix(EYE[0], angles[:, 0]) @ axis_angle_to_matrix(EYE[1], angles[:, 1])
            @ axis_angle_to_matrix(EYE[2], angles[:, 2]))


def test_rotation_log_equals_matrix_to_rotvec_away_from_pi():
    rng = np.random.default_rng(3)
    v = rng.normal(size=(400, 3))
    v *= (rng.uniform(0.0, 3.0, 400) / np.linalg.norm(v, axis=1))[:, None]
    v[:5] = [0.0, 0.0, 0.0]        # identity: the small-angle branch
    np.testing.assert_allclose(_log(rotvec_to_matrix(v)), v, atol=1e-9)
    np.testing.assert_allclose(_log(rotvec_to_matrix(v)), matrix_to_rotvec(rotvec_to_matrix(v)),
                               atol=1e-9)


def test_xyz_products_give_rx_ry_rz():
    rng = np.random.default_rng(4)
    angles = rng.uniform(-np.pi, np.pi, (300, 3))
    trig = np.ones((300, 3, 3))
    trig[:, :, 1] = np.cos(angles)
    trig[:, :, 2] = np.sin(angles)
    got = (_trig_products(trig)[:, 0] @ _XYZ_COEF).reshape(-1, 3, 3)
    np.testing.assert_allclose(got, _compose_xyz(angles), atol=1e-12)


def test_tait_bryan_recovers_the_angles():
    rng = np.random.default_rng(5)
    angles = rng.uniform(-np.pi, np.pi, (300, 3))
    angles[:, 1] /= 2.0 + 1e-6      # b in (-pi/2, pi/2): the unique branch
    out = np.empty((300, 3))
    _tait_bryan_xyz(_compose_xyz(angles), out)
    np.testing.assert_allclose(out, angles, atol=1e-9)


def _wrap(a):
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


def _clamp_reference(a, lo, hi):
    inside = (a >= lo) & (a <= hi)
    to_lo = np.abs(_wrap(lo - a))
    to_hi = np.abs(_wrap(a - hi))
    return np.where(inside, a, np.where(to_lo <= to_hi, lo, hi))


def test_clamp_equals_the_plain_formula():
    rng = np.random.default_rng(6)
    a = rng.uniform(-np.pi, np.pi, (1000, 3))
    lo = rng.uniform(-np.pi, 0.5, (1000, 3))
    hi = lo + rng.uniform(0.0, 3.0, (1000, 3))
    a[:10] = lo[:10]               # on the limits exactly
    a[10:20] = hi[10:20]
    a[20, 0] = np.nan
    np.testing.assert_array_equal(_clamp(a, lo, hi), _clamp_reference(a, lo, hi))
    np.testing.assert_array_equal(_clamp(a, lo, hi, np.empty((2,) + a.shape)),
                                  _clamp_reference(a, lo, hi))


# -- the whole solver against its previous implementation ----------------------------------


def _tait_bryan_reference(r):
    out = np.empty((len(r), 3))
    out[:, 0] = np.arctan2(-r[:, 1, 2], r[:, 2, 2])
    out[:, 1] = np.arcsin(np.clip(r[:, 0, 2], -1.0, 1.0))
    out[:, 2] = np.arctan2(-r[:, 0, 1], r[:, 0, 0])
    return out


class ReferenceSolve:
    """The solver's per-frame algorithm step by step with generic helpers."""

    def __init__(self, solver):
        self.s = solver
        self.previous = None
        self.previous_alt = None

    def _continue_gimbal(self, local, angles, held):
        """Under a held parent: a, c moved towards the last frame's along the gimbal
        lock's free direction (a + e, c - sign(b) e), e = w * that direction's share of
        the difference, w = lambda^2 / (2 - 2 |sin b| + lambda^2)."""
        s = self.s
        parent = np.where(s.parent_index[s._group] >= 0, s.parent_index[s._group],
                          s.location_index)
        lam2 = 0.25 ** 2
        for i in range(s._n_fit):
            if parent[i] < 0 or not held[parent[i]] or not s._full[i]:
                continue
            prev = self.previous[i] * s._flip[i]
            if self.previous_alt[i]:
                prev = np.array([prev[0] - np.pi, np.pi - prev[1], prev[2] - np.pi])
            sin_b = float(np.clip(local[i, 0, 2], -1.0, 1.0))
            sign = -1.0 if sin_b < 0 else 1.0
            w = lam2 / (2.0 * (1.0 - abs(sin_b)) + lam2)
            # the free direction's difference wrapped as one angle (the other branch is
            # the same point on it)
            e = 0.5 * w * _wrap(_wrap(prev[0] - angles[i, 0])
                                - sign * _wrap(prev[2] - angles[i, 2]))
            angles[i, 0] = _wrap(angles[i, 0] + e)
            angles[i, 2] = _wrap(angles[i, 2] - sign * e)

    def __call__(self, segment_rot, gm_rot=None, held=None):
        s = self.s
        if s.location_index >= 0:
            gm_rot = segment_rot[s.location_index]
        elif gm_rot is None:
            gm_rot = EYE
        parents = np.concatenate([segment_rot, gm_rot[None]], axis=0)[s.parent_index]
        rel = np.swapaxes(parents, -1, -2) @ segment_rot
        out = s.rest_values.copy()
        target = rel[s._group]
        if s._multi.size:
            group_rel = rel[s._multi_group]
            share_vec = np.einsum("nij,nj->ni", s._multi_share, matrix_to_rotvec(group_rel))
            own = np.einsum("nji,nj->ni", s._multi_basis, share_vec)
            shared = s._multi_basis @ _compose_xyz(own) @ s._multi_basis_t
            pieces = np.concatenate([shared, EYE[None]], axis=0)
            before = pieces[s._before[:, 0]] @ pieces[s._before[:, 1]]
            after = pieces[s._after[:, 0]] @ pieces[s._after[:, 1]]
            residual = np.swapaxes(before, -1, -2) @ group_rel @ np.swapaxes(after, -1, -2)
            target[s._multi] = np.where(s._takes_rest[:, None, None], residual, shared)
        local = s._basis_t @ target @ s._basis
        angles = _tait_bryan_reference(local)
        if held is not None and self.previous is not None:
            self._continue_gimbal(local, angles, held)
        alt_sign = np.array([1.0, -1.0, 1.0])
        both = np.concatenate([angles, _wrap(angles * alt_sign + np.pi)]) * s._flip2
        clamped = _clamp_reference(both, s._lo2, s._hi2)
        miss = np.abs(clamped - both).sum(axis=1)
        n = s._n_fit
        if self.previous is not None:
            jump = np.abs(_wrap(clamped - np.concatenate([self.previous, self.previous])))
            closer = jump[n:].sum(axis=1) < jump[:n].sum(axis=1)
        else:
            closer = np.zeros(n, dtype=bool)
        better = miss[n:] + 1e-9 < miss[:n]
        tie = np.abs(miss[n:] - miss[:n]) <= 1e-9
        use_alt = s._full & (better | (tie & closer))
        chosen = np.where(use_alt[:, None], clamped[n:], clamped[:n])
        self.previous = chosen
        self.previous_alt = use_alt
        out[s._out_slots] = chosen[s._mask]
        return out


def _random_poses(skeleton, rng, n):
    """DOF anywhere within the limits (past 90 degree shoulders included)."""
    lim = skeleton.dof_limits
    dof = rng.uniform(lim[:, 0], lim[:, 1], (n, len(lim)))
    # Every other frame a small step from the previous one: the continuity rule matters.
    dof[1::2] = dof[0::2] + rng.normal(0.0, 0.02, dof[0::2].shape)
    return np.clip(dof, lim[:, 0], lim[:, 1])


@pytest.mark.parametrize("location", ["pelvis", None])
def test_solver_equals_its_reference_on_random_poses(skeleton, location):
    rng = np.random.default_rng(7)
    solver = OrientationSolver(skeleton, SEGMENTS, location_segment=location,
                               lock_resolution=0.0)
    reference = ReferenceSolve(OrientationSolver(skeleton, SEGMENTS, location_segment=location))
    gm = skeleton.rest_gm.copy()
    for dof in _random_poses(skeleton, rng, 120):
        gm[:3, :3] = rotvec_to_matrix(rng.normal(0.0, 1.0, 3))
        g = forward_kinematics(skeleton, dof, gm)
        rot = g[solver.nodes, :3, :3]
        np.testing.assert_allclose(solver.solve(rot, gm[:3, :3]),
                                   reference(rot, gm[:3, :3]), atol=1e-9)


def test_solver_equals_its_reference_through_branch_ties(skeleton):
    """A shoulder turned onto its medial rotation limit: there both Tait-Bryan branches
    fit the limits exactly (flexion -30, abduction 150, rotation 90 degrees is also
    flexion 150, abduction 30, rotation -90), and the last frame's branch decides."""
    solver = OrientationSolver(skeleton, SEGMENTS, lock_resolution=0.0)
    reference = ReferenceSolve(OrientationSolver(skeleton, SEGMENTS))
    index = [skeleton.dof_index(f"l_shoulder_{axis}")
             for axis in ("flexion", "abduction", "medial_rotation")]
    slots = np.searchsorted(solver.scope_dof, index)
    for rotation in np.linspace(70.0, 90.0, 21):
        dof = skeleton.rest_dof.copy()
        dof[index] = np.radians([-30.0, 150.0, rotation])
        rot = forward_kinematics(skeleton, dof, skeleton.rest_gm)[solver.nodes, :3, :3]
        got = solver.solve(rot)
        np.testing.assert_allclose(got, reference(rot), atol=1e-9)
        np.testing.assert_allclose(got[slots], dof[index], atol=1e-9)


def test_solver_equals_its_reference_with_three_sharing_joints(skeleton):
    shares = {"lumbar_lower": 1.0, "lumbar_upper": 1.0, "thoracic_lower": 1.0,
              "thoracic_upper": 0.0}
    segments = ["pelvis", "thorax", "head", "l_upper_arm"]
    solver = OrientationSolver(skeleton, segments, shares, lock_resolution=0.0)
    reference = ReferenceSolve(OrientationSolver(skeleton, segments, shares))
    rng = np.random.default_rng(8)
    for dof in _random_poses(skeleton, rng, 60):
        rot = forward_kinematics(skeleton, dof, skeleton.rest_gm)[solver.nodes, :3, :3]
        np.testing.assert_allclose(solver.solve(rot), reference(rot), atol=1e-9)


def test_solver_equals_its_reference_on_arbitrary_orientations(skeleton):
    """Sensor orientations no posture explains: clamping and branch choice everywhere."""
    rng = np.random.default_rng(9)
    solver = OrientationSolver(skeleton, SEGMENTS, lock_resolution=0.0)
    reference = ReferenceSolve(OrientationSolver(skeleton, SEGMENTS))
    for _ in range(200):
        v = rng.normal(size=(len(SEGMENTS), 3))
        v *= (rng.uniform(0.0, 2.5, len(SEGMENTS)) / np.linalg.norm(v, axis=1))[:, None]
        rot = rotvec_to_matrix(v)
        np.testing.assert_allclose(solver.solve(rot), reference(rot), atol=1e-9)


# -- the action's cached bookkeeping -------------------------------------------------------


class ReferenceAvailability(WeightTrajectory):
    """The availability trajectory computing every frame (no idle shortcut)."""

    def __init__(self, n, fade_s):
        super().__init__(n)
        self.fade_s = fade_s
        self.progress = np.ones(n)
        self.goal = np.ones(n)
        self.t = None

    def set_available(self, available):
        self.goal = np.asarray(available, dtype=float).copy()

    def value(self, t):
        own = super().value(t)
        if self.t is not None and t > self.t:
            step = 1.0 if self.fade_s <= 0 else (t - self.t) / self.fade_s
            self.progress = self.progress + np.clip(self.goal - self.progress, -step, step)
        self.t = t
        return own * cubic_step(self.progress)


def test_availability_idles_only_when_settled():
    rng = np.random.default_rng(10)
    fast, slow = AvailabilityTrajectory(6, 0.3), ReferenceAvailability(6, 0.3)
    for traj in (fast, slow):
        traj.retarget(1.0, 0.2, 0.0)
    t = 0.0
    for _ in range(400):
        t += rng.uniform(0.0, 0.05)
        if rng.uniform() < 0.05:
            available = rng.uniform(size=6) < 0.6
            fast.set_available(available)
            slow.set_available(available)
        np.testing.assert_array_equal(fast.value(t), slow.value(t))


def _calibrated_action(skeleton):
    agent = Agent("perf", skeleton)
    # Random orientations every frame are no performer: the rotation limit and the
    # gimbal-lock continuity (each frame unrelated to the last) are off; so is carrying
    # lost sensors (the generic pipeline holds them).
    action = agent.create_action("live-mocap", "live", tracker_axes=["+z", "-x", "-y"],
                                 tracker_origin=[0.1, 2.0, -1.0], max_joint_step=0.0,
                                 lock_resolution=0.0, carry=False)
    cal = action.calibrate(window_s=0.05)
    pos, quat = segment_poses(skeleton, skeleton.rest_dof[None], skeleton.rest_gm[None],
                              SEGMENTS)
    world_to_tracker = action.alignment
    r = quat_to_matrix(world_to_tracker.rotation)
    tracker_pos = (pos[0] - world_to_tracker.translation) @ r
    tracker_quat = quat_multiply(world_to_tracker.rotation * [1, -1, -1, -1], quat[0])
    valid = np.ones(len(SEGMENTS), dtype=bool)
    k = 0
    while cal.result is None:
        action.feed(SensorFrame("tracker", k, tracker_pos, tracker_quat, valid, int(k * 1e7)))
        k += 1
    agent.start("live", duration=0.0)
    agent.update(0.0)
    return agent, action


def test_action_frames_equal_the_generic_pipeline_through_sensor_losses(skeleton):
    """Per frame: scope values, GM, flags and availability as the generic helpers give
    them, while sensors get lost and come back in changing combinations."""
    agent, action = _calibrated_action(skeleton)
    cal = action.calibration
    reference = ReferenceSolve(OrientationSolver(skeleton, SEGMENTS))
    # The state the calibrated action starts from (one frame already solved).
    reference.previous = action.solver._previous.copy()
    reference.previous_alt = action.solver._previous_alt.copy()
    held = action._held_rot.copy()
    held_loc = action._held_loc.copy()
    values = action.scope.values.copy()
    slot = action._solver_slot
    rng = np.random.default_rng(11)
    for i in range(150):
        valid = np.ones(len(SEGMENTS), dtype=bool)
        if i % 30 >= 10:                      # runs of frames with one or two lost sensors
            valid[rng.choice(len(SEGMENTS), 1 + (i // 30) % 2, replace=False)] = False
        tracker_pos = rng.normal(0.0, 1.0, (len(SEGMENTS), 3))
        tracker_quat = _random_quats(rng, len(SEGMENTS))
        action.feed(SensorFrame("tracker", 100 + i, tracker_pos, tracker_quat, valid,
                                int(1e9 + i * 1e7)))
        t = 1.0 + 0.01 * i
        agent.update(t)
        world_q = quat_multiply(action.alignment.rotation, tracker_quat)
        rot = quat_to_matrix(cal.segment_orientations(world_q))
        held[valid] = rot[valid]
        want = reference(held, held=None if valid.all() else ~valid)
        own = action._own_slots[~valid]
        keep = own[:, : action.scope.size].any(axis=0)
        new_values = values.copy()
        new_values[slot] = want
        values = np.where(keep, values, new_values)
        np.testing.assert_allclose(action.scope.values, values, atol=1e-9)
        world_p = action.alignment.apply(tracker_pos, tracker_quat)[0]
        if valid[0]:
            held_loc = world_p[0] + held[0] @ cal.location_offset
        np.testing.assert_allclose(action.scope.gm[:3, :3], held[0], atol=1e-12)
        np.testing.assert_allclose(action.scope.gm[:3, 3], held_loc, atol=1e-12)
        lost = [SEGMENTS[k] for k in np.flatnonzero(~valid)]
        assert action.flags == ({"lost_sensors": lost} if lost else {})
        np.testing.assert_array_equal(action.scope.trajectory._avail_target,
                                      (~own.any(axis=0)).astype(float))


def test_availability_hands_out_the_same_views_while_nothing_changes():
    """The agent caches its blend weights while its trajectories hand out the same
    arrays: a settled availability keeps its views, a change gives new ones with the
    new values."""
    traj = AvailabilityTrajectory(4, 0.3)
    traj.retarget(1.0, 0.0, 0.0)
    traj.value(0.0)
    current, presence = traj.current, traj.presence
    traj.value(0.1)
    assert traj.current is current and traj.presence is presence
    assert not current.flags.writeable
    traj.set_available(np.array([True, False, True, True]))
    traj.value(0.2)
    assert traj.current is not current
    np.testing.assert_allclose(traj.current, [1.0, cubic_step(1.0 - 0.1 / 0.3), 1.0, 1.0])
    for t in (0.6, 0.7):                      # settled again: the views stay
        traj.value(t)
    settled = traj.current
    traj.value(0.8)
    assert traj.current is settled
    np.testing.assert_array_equal(settled, [1.0, 0.0, 1.0, 1.0])
