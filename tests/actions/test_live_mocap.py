"""The live-mocap action in process: calibration, reconstruction, lost sensors, scope."""

import numpy as np
import pytest

from mocapd.animation.action import ActionStateError
from mocapd.animation.agent import Agent
from mocapd.drivers.frame import SensorFrame
from mocapd.evaluation.segment_poses import segment_poses
from mocapd.mocap.calibration import Calibration, CalibrationError
from mocapd.mocap.placement import load_profile
from mocapd.models.humanoid import build_humanoid
from mocapd.rotations import matrix_to_quat, quat_multiply, rotvec_to_quat
from mocapd.simulators.performer import SensorMount, VirtualPerformer, z_down_transmitter
from mocapd.simulators.source import TrackSource

RATE = 100.0
SENSED_JOINTS = ["l_shoulder", "r_shoulder", "l_elbow", "r_elbow", "l_hip", "r_hip",
                 "l_knee", "r_knee"]


@pytest.fixture(scope="module")
def skeleton():
    return build_humanoid(1.75)


def _motion(skeleton, seconds=3.0, still=1.5, seed=3):
    """Rest posture for ``still`` s (calibration), then sinusoids on the sensed joints,
    the spine and the neck, while the body walks and turns."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, still + seconds, 1.0 / RATE)
    dof = np.tile(skeleton.rest_dof, (len(t), 1))
    gm = np.tile(skeleton.rest_gm, (len(t), 1, 1))
    moving = t >= still
    tau = np.where(moving, t - still, 0.0)
    ramp = np.clip(tau / 0.5, 0.0, 1.0)
    names = SENSED_JOINTS + ["lumbar_lower", "thoracic_lower", "neck_lower", "skullbase"]
    for name in names:
        joint = skeleton.joint(name)
        lim = skeleton.dof_limits[joint.dofs]
        mid, half = lim.mean(axis=1), 0.4 * (lim[:, 1] - lim[:, 0]) / 2
        freq = rng.uniform(0.3, 1.2, len(joint.dofs))
        dof[:, joint.dofs] = ramp[:, None] * (mid + half * np.sin(2 * np.pi * freq * tau[:, None]))
    yaw = 0.6 * np.sin(0.5 * tau)
    gm[:, :3, :3] = np.array([[[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
                              for a in yaw])
    gm[:, 0, 3] += 0.3 * np.sin(0.7 * tau)
    gm[:, 2, 3] += 0.4 * tau
    gm[:, 1, 3] += 0.02 * np.sin(3 * tau)
    return t, dof, gm


def _performer(skeleton, t, dof, gm, segments, seed=11, **kw):
    pos, quat = segment_poses(skeleton, dof, gm, segments)
    rng = np.random.default_rng(seed)
    mounts = [SensorMount(i, rotvec_to_quat(rng.normal(0, 1.0, 3)), rng.normal(0, 0.05, 3))
              for i in range(len(segments))]
    p_wt, q_wt = z_down_transmitter((0.0, 2.2, -1.0))
    perf = VirtualPerformer(TrackSource(t, pos, quat, loop=False), mounts,
                            transmitter_position=p_wt, transmitter_orientation=q_wt, **kw)
    return perf, mounts


def _frame(device, seq, sample, t):
    return SensorFrame(device=device, sequence=seq, position=sample.position,
                       orientation=sample.orientation, valid=sample.valid,
                       received_ns=int(t * 1e9), decoded_ns=int(t * 1e9))


Z_DOWN_AXES = ("+z", "-x", "-y")  # the z_down_transmitter pose, in world terms


def _action(agent, **params):
    params.setdefault("tracker_axes", Z_DOWN_AXES)
    params.setdefault("tracker_origin", (0.0, 2.2, -1.0))
    return agent.create_action("live-mocap", "live", **params)


def _calibrate(action, perf, t, skeleton, rest_location=None):
    cal = action.calibrate(window_s=0.5, rest_location=rest_location)
    i = 0
    while cal.result is None:
        action.feed(_frame("tracker", i, perf.sample(t[i]), t[i]))
        i += 1
        assert i < len(t), cal.status
    return i


@pytest.mark.parametrize("lock_resolution", [0.0, None])
def test_reconstructs_the_source_motion(skeleton, lock_resolution):
    """Exact readings give the motion back exactly with the exact decomposition; with the
    gimbal-lock continuity on (the default) the segments' orientations still do, and the
    DOF within its small step where the motion passes near a shoulder's or hip's lock."""
    t, dof, gm = _motion(skeleton)
    segments = load_profile("default-12").segments
    perf, _mounts = _performer(skeleton, t, dof, gm, segments)
    agent = Agent("performer", skeleton)
    action = _action(agent) if lock_resolution is None else _action(
        agent, lock_resolution=lock_resolution)
    with pytest.raises(ActionStateError, match="not calibrated"):
        agent.start("live")
    pelvis_rest = skeleton.rest_gm[:3, 3]
    i0 = _calibrate(action, perf, t, skeleton, rest_location=pelvis_rest)
    assert action.calibration is not None
    assert np.all(action.calibration.angular_residual_deg < 1e-3)
    agent.start("live", duration=0.0)
    worst_angle = 0.0
    worst_position = 0.0
    worst_turn = 0.0
    for i in range(i0, len(t)):
        action.feed(_frame("tracker", i, perf.sample(t[i]), t[i]))
        posture = agent.update(t[i])
        for name in SENSED_JOINTS:
            d = skeleton.joint(name).dofs
            worst_angle = max(worst_angle, float(np.abs(posture.dof[d] - dof[i, d]).max()))
        worst_position = max(worst_position, float(np.abs(posture.gm[:3, 3] - gm[i, :3, 3]).max()))
        _, got = segment_poses(skeleton, posture.dof[None], posture.gm[None], segments)
        _, want = segment_poses(skeleton, dof[i][None], gm[i][None], segments)
        dots = np.minimum(np.abs(np.einsum("ij,ij->i", got[0], want[0])), 1.0)
        worst_turn = max(worst_turn, float(np.degrees(2.0 * np.arccos(dots)).max()))
    assert worst_position < 1e-9
    if lock_resolution == 0.0:
        assert np.degrees(worst_angle) < 1e-6
        assert worst_turn < 1e-4
    else:
        assert np.degrees(worst_angle) < 1.0
        assert worst_turn < 0.02


def test_segment_orientations_match_with_the_spine_shared(skeleton):
    t, dof, gm = _motion(skeleton, seconds=2.0)
    segments = load_profile("default-12").segments
    perf, _ = _performer(skeleton, t, dof, gm, segments)
    agent = Agent("performer", skeleton)
    action = _action(agent)
    i0 = _calibrate(action, perf, t, skeleton)
    agent.start("live", duration=0.0)
    nodes = [skeleton.segment_node(s) for s in segments]
    _true_pos, true_quat = segment_poses(skeleton, dof, gm, segments)
    errors = []
    for i in range(i0, len(t)):
        action.feed(_frame("tracker", i, perf.sample(t[i]), t[i]))
        agent.update(t[i])
        got = matrix_to_quat(agent.kinematics.global_[nodes, :3, :3])
        dots = np.abs(np.sum(got * true_quat[i], axis=1)).clip(0, 1)
        errors.append(np.degrees(2 * np.arccos(dots)))
    errors = np.array(errors)
    # The thorax/head sit above multijoint groups: the last joint absorbs the residual,
    # but a 2-DOF joint cannot take a twist about its missing axis.
    assert errors.max() < 0.5, errors.max(axis=0)


def test_calibration_refuses_motion_and_missing_sensors(skeleton):
    t, dof, gm = _motion(skeleton, seconds=1.0, still=0.0)
    segments = load_profile("default-12").segments
    perf, _ = _performer(skeleton, t, dof, gm, segments, dropouts=[(3, 0.0, 0.2)])
    agent = Agent("performer", skeleton)
    action = _action(agent)
    cal = action.calibrate(window_s=0.5)
    action.feed(_frame("tracker", 0, perf.sample(0.0), 0.0))
    assert cal.status.state == "waiting" and "head" in cal.status.reason
    reasons = set()
    for i in range(30, 90):
        action.feed(_frame("tracker", i, perf.sample(t[i]), t[i]))
        reasons.add(cal.status.reason.split(":")[0])
    assert cal.result is None
    assert "stand still in the reference posture" in reasons


def test_calibration_file_round_trip(skeleton, tmp_path):
    t, dof, gm = _motion(skeleton, seconds=0.1)
    segments = load_profile("default-12").segments
    perf, _ = _performer(skeleton, t, dof, gm, segments)
    agent = Agent("performer", skeleton)
    action = _action(agent)
    _calibrate(action, perf, t, skeleton)
    path = tmp_path / "cal.json"
    action.calibration.save(path)
    loaded = Calibration.load(path)
    np.testing.assert_allclose(loaded.offsets, action.calibration.offsets)
    np.testing.assert_allclose(loaded.location_offset, action.calibration.location_offset)
    second = Agent("other", skeleton).create_action(
        "live-mocap", "live", calibration=str(path), tracker_axes=Z_DOWN_AXES)
    assert second.calibration is not None
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(CalibrationError, match="not a mocapd calibration"):
        Calibration.load(tmp_path / "bad.json")


def test_lost_sensor_fades_its_parts_and_comes_back(skeleton):
    t, dof, gm = _motion(skeleton, seconds=3.0)
    segments = load_profile("default-12").segments
    lost = segments.index("l_forearm")
    perf, _ = _performer(skeleton, t, dof, gm, segments, dropouts=[(lost, 2.0, 3.0)])
    agent = Agent("performer", skeleton)
    # (carry off: lost from its first frame; carried, the first 0.1 s follow its last
    # readings: tests/actions/test_live_mocap_carry.py)
    action = _action(agent, fade=0.2, carry=False)
    i0 = _calibrate(action, perf, t, skeleton)
    agent.start("live", duration=0.0)
    elbow = skeleton.joint("l_elbow").dofs
    shoulder = skeleton.joint("r_shoulder").dofs
    slot = np.searchsorted(action.scope.dof, elbow)
    other = np.searchsorted(action.scope.dof, shoulder)
    held = None
    weights = []
    for i in range(i0, len(t)):
        action.feed(_frame("tracker", i, perf.sample(t[i]), t[i]))
        agent.update(t[i])
        effective = action.scope.effective
        weights.append((t[i], effective[slot].max(), effective[other].min()))
        if 2.0 <= t[i] < 3.0:
            assert action.flags == {"lost_sensors": ["l_forearm"]}
            if held is None:
                held = action.scope.values[slot].copy()
            np.testing.assert_array_equal(action.scope.values[slot], held)
    w = np.array(weights)
    during = w[(w[:, 0] > 2.25) & (w[:, 0] < 3.0)]
    assert np.all(during[:, 1] == 0.0)            # faded out
    assert np.all(w[:, 2] == 1.0)                  # the other arm never faded
    after = w[w[:, 0] > 3.25]
    assert np.all(after[:, 1] == 1.0)              # back in
    steps = np.abs(np.diff(w[:, 1]))
    assert steps.max() < 0.2                       # a transition, not a jump


def test_scope_leaves_hands_and_feet_to_other_actions(skeleton):
    agent = Agent("performer", skeleton)
    action = _action(agent)
    assert {"PELVIS", "ABDOMEN", "THORAX", "NECK", "HEAD", "L_U_ARM", "R_U_ARM", "L_L_ARM",
            "R_L_ARM", "L_THIGH", "R_THIGH", "L_LEG", "R_LEG"} == set(action.parts)
    assert action.scope.drives_location
    arms = Agent("a", skeleton).create_action("live-mocap", "live", placement="full-16")
    assert {"L_FIST", "R_FIST", "L_FOOT", "R_FOOT"} <= set(arms.parts)


def test_several_devices_feed_one_agent(skeleton, tmp_path):
    """Three four-sensor trackers (e.g. Fastraks) make the default twelve."""
    profile = tmp_path / "three.toml"
    segments = load_profile("default-12").segments
    rows = [f'[[sensor]]\ndevice = "fastrak-{i // 4}"\nindex = {i % 4}\nsegment = "{s}"\n'
            for i, s in enumerate(segments)]
    profile.write_text('name = "three-fastraks"\n' + "".join(rows))
    t, dof, gm = _motion(skeleton, seconds=1.0)
    perf, _ = _performer(skeleton, t, dof, gm, segments)
    agent = Agent("performer", skeleton)
    action = _action(agent, placement=str(profile),
                     devices=["fastrak-0", "fastrak-1", "fastrak-2"])

    def feed(i):
        s = perf.sample(t[i])
        for k in range(3):
            part = slice(4 * k, 4 * k + 4)
            sub = type(s)(s.position[part], s.orientation[part], s.valid[part])
            action.feed(_frame(f"fastrak-{k}", i, sub, t[i]))

    cal = action.calibrate(window_s=0.5, rest_location=skeleton.rest_gm[:3, 3])
    i = 0
    while cal.result is None:
        feed(i)
        i += 1
    agent.start("live", duration=0.0)
    for j in range(i, len(t)):
        feed(j)
        posture = agent.update(t[j])
    d = skeleton.joint("r_knee").dofs
    np.testing.assert_allclose(posture.dof[d], dof[-1, d], atol=1e-9)


def test_smoothing_reports_its_delay(skeleton):
    agent = Agent("performer", skeleton)
    action = _action(agent, smoothing=True, min_cutoff=2.0)
    assert action.smoothing_delay_s == pytest.approx(1 / (2 * np.pi * 2.0))
    plain = Agent("p", skeleton).create_action("live-mocap", "live")
    assert plain.smoothing_delay_s == 0.0


def test_rest_orientation_sanity(skeleton):
    # The mounting rotation is absorbed: a sensor turned on its segment still reads rest.
    q = rotvec_to_quat(np.array([0.3, -1.0, 0.2]))
    np.testing.assert_allclose(np.abs(quat_multiply(q, [1.0, 0, 0, 0])), np.abs(q))
    t, dof, gm = _motion(skeleton, seconds=0.1)
    segments = load_profile("default-12").segments
    perf, mounts = _performer(skeleton, t, dof, gm, segments)
    assert not any(np.allclose(m.rotation, [1, 0, 0, 0]) for m in mounts)
    action = _action(Agent("performer", skeleton))
    _calibrate(action, perf, t, skeleton)
    sample = perf.sample(0.0)
    _, world = action.alignment.apply(sample.position, sample.orientation)
    segment = action.calibration.segment_orientations(world)
    np.testing.assert_allclose(np.abs(segment[:, 0]), 1.0, atol=1e-9)  # all at rest


def test_one_euro_smooths_a_still_sensor_and_follows_a_moving_one():
    from mocapd.mocap.one_euro import OneEuroFilter

    rng = np.random.default_rng(0)
    f = OneEuroFilter(min_cutoff=1.0, beta=2.0)
    t = np.arange(0, 4, 0.01)
    still = rng.normal(0, 1e-3, (len(t), 1, 3))
    out = np.array([f(x, ti) for x, ti in zip(still, t, strict=True)])
    assert out[100:].std() < 0.3 * still[100:].std()            # jitter removed at rest
    f.reset()
    ramp = (t * 1.0)[:, None, None] * np.ones((1, 1, 3))          # 1 m/s
    out = np.array([f(x, ti) for x, ti in zip(ramp, t, strict=True)])
    lag = ramp[200:, 0, 0] - out[200:, 0, 0]
    assert 0 < lag.mean() < 0.05                                  # follows within 5 cm


def test_live_mocap_takes_a_location_mode(skeleton):
    """Started in dynamic mode after another action took the agent 4 m away, the
    performer's motion goes on from there instead of pulling the agent back onto the
    tracker's absolute position."""
    from support.section4 import DT, LineMover

    segments = load_profile("default-12").segments
    pos, quat = segment_poses(skeleton, skeleton.rest_dof[None], skeleton.rest_gm[None],
                              segments)
    valid = np.ones(len(segments), dtype=bool)
    agent = Agent("h", skeleton)
    live = agent.create_action("live-mocap", "live")
    calibrator = live.calibrate(window_s=0.05)
    k = 0
    while calibrator.result is None:
        live.feed(SensorFrame("tracker", k, pos[0], quat[0], valid, int(k * 1e7)))
        k += 1
    agent.add_action(LineMover("away", skeleton, start=(4.0, 0.0, 4.0),
                               velocity=(0.0, 0.0, 0.5)))
    agent.start("away", duration=0.0, t=0.0)
    for i in range(31):
        agent.update(i * DT)
    here = agent.posture.gm[:3, 3].copy()
    agent.stop("away", duration=0.3, t=31 * DT)
    agent.start("live", duration=0.3, t=31 * DT, location="dynamic")
    path = []
    for i in range(31, 121):
        # the performer steps 2 cm along +x each frame, in the tracker's frame
        moved = pos[0] + np.array([0.02 * (i - 31), 0.0, 0.0])
        live.feed(SensorFrame("tracker", k + i, moved, quat[0], valid,
                              int((i * DT) * 1e9)))
        path.append(agent.update(i * DT).gm[:3, 3].copy())
    path = np.array(path)
    assert np.linalg.norm(path[0][[0, 2]] - here[[0, 2]]) < 0.05  # no jump back
    assert np.linalg.norm(path[-1][[0, 2]] - here[[0, 2]]) > 1.0  # it follows the steps
    assert np.linalg.norm(path[:, [0, 2]], axis=1).min() > 3.0   # never near the origin
