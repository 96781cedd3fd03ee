"""The virtual performer: segment motion to tracker-frame sensor readings."""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.rotations import (
    quat_to_matrix,
    quat_to_rotvec,
    rigid_inverse,
    rigid_matrix,
    rotvec_to_quat,
)
from mocapd.simulators.performer import SensorMount, VirtualPerformer, z_down_transmitter
from mocapd.simulators.source import StaticSource, TrackSource


def random_track(segments=4, frames=50, seed=0) -> TrackSource:
    rng = np.random.default_rng(seed)
    times = np.arange(frames) / 100.0
    pos = np.cumsum(rng.normal(0, 0.01, (frames, segments, 3)), axis=0) + [0.5, 1.0, 0.2]
    rv = np.cumsum(rng.normal(0, 0.05, (frames, segments, 3)), axis=0)
    return TrackSource(times, pos, rotvec_to_quat(rv), loop=False)


def same_rotation(q1, q2, atol=1e-9):
    np.testing.assert_allclose(quat_to_matrix(q1), quat_to_matrix(q2), atol=atol)


def test_identity_mounting_and_transmitter_read_the_segment_poses():
    track = random_track()
    performer = VirtualPerformer(track, [SensorMount(i) for i in range(4)])
    assert performer.sensor_count == 4
    for t in (0.0, 0.123, 0.3, 0.49):
        reading, truth = performer.sample(t), track.sample(t)
        np.testing.assert_allclose(reading.position, truth.position, atol=1e-12)
        same_rotation(reading.orientation, truth.orientation)
        assert reading.valid.all()


def test_known_mounting_and_transmitter_compose_as_matrices():
    track = random_track(segments=3, seed=4)
    rng = np.random.default_rng(9)
    mounts = [SensorMount(2, rotvec_to_quat(rng.normal(0, 1, 3)), rng.normal(0, 0.1, 3)),
              SensorMount(0, rotvec_to_quat(rng.normal(0, 1, 3)), rng.normal(0, 0.1, 3)),
              SensorMount(2, rotvec_to_quat(rng.normal(0, 1, 3)), rng.normal(0, 0.1, 3))]
    p_wt = np.array([0.3, 0.9, -0.4])
    q_wt = rotvec_to_quat(np.array([0.4, -1.2, 2.0]))
    performer = VirtualPerformer(track, mounts, transmitter_position=p_wt,
                                 transmitter_orientation=q_wt)
    t = 0.2345
    seg = track.sample(t)
    reading = performer.sample(t)
    t_tw = rigid_inverse(rigid_matrix(quat_to_matrix(q_wt), p_wt))
    for i, m in enumerate(mounts):
        t_wg = rigid_matrix(quat_to_matrix(seg.orientation[m.segment]), seg.position[m.segment])
        t_gs = rigid_matrix(quat_to_matrix(m.rotation), m.offset)
        expected = t_tw @ t_wg @ t_gs
        np.testing.assert_allclose(reading.position[i], expected[:3, 3], atol=1e-12)
        np.testing.assert_allclose(quat_to_matrix(reading.orientation[i]), expected[:3, :3],
                                   atol=1e-12)


def test_z_down_transmitter_axes():
    p_wt, q_wt = z_down_transmitter(position=(0.0, 1.0, 0.0), forward=(0.0, 0.0, 1.0))
    r = quat_to_matrix(q_wt)
    np.testing.assert_allclose(r[:, 0], [0, 0, 1], atol=1e-12)  # X forward
    np.testing.assert_allclose(r[:, 2], [0, -1, 0], atol=1e-12)  # Z down
    np.testing.assert_allclose(np.cross(r[:, 0], r[:, 1]), r[:, 2], atol=1e-12)
    # A sensor 0.5 m above and 0.2 m in front of the transmitter, level with world.
    src = StaticSource([[0.0, 1.5, 0.2]], [[1.0, 0.0, 0.0, 0.0]])
    reading = VirtualPerformer(src, [SensorMount(0)], transmitter_position=p_wt,
                               transmitter_orientation=q_wt).sample(0.0)
    np.testing.assert_allclose(reading.position[0], [0.2, 0.0, -0.5], atol=1e-12)
    # A sensor aligned with world reads the inverse of the transmitter's rotation.
    np.testing.assert_allclose(quat_to_matrix(reading.orientation[0]), r.T, atol=1e-12)
    with pytest.raises(ValueError):
        z_down_transmitter(forward=(0.0, 1.0, 0.0))


def test_hemisphere_folds_positions_behind_it():
    src = StaticSource([[0.5, 0.1, 0.2], [-0.5, 0.1, 0.2]], [[1, 0, 0, 0], [1, 0, 0, 0]])
    mounts = [SensorMount(0), SensorMount(1)]
    reading = VirtualPerformer(src, mounts, hemisphere="front").sample(0.0)
    np.testing.assert_allclose(reading.position, [[0.5, 0.1, 0.2], [0.5, -0.1, -0.2]])
    same_rotation(reading.orientation, [[1, 0, 0, 0], [1, 0, 0, 0]])
    reading = VirtualPerformer(src, mounts, hemisphere=(0, 0, -1)).sample(0.0)  # upper
    np.testing.assert_allclose(reading.position, [[-0.5, -0.1, -0.2], [0.5, -0.1, -0.2]])
    with pytest.raises(ValueError, match="unknown hemisphere"):
        VirtualPerformer(src, mounts, hemisphere="sideways")


def test_noise_has_the_configured_spread_and_is_seeded():
    src = StaticSource(np.zeros((200, 3)) + [0.3, 0.0, 0.0], np.tile([1.0, 0, 0, 0], (200, 1)))
    mounts = [SensorMount(i) for i in range(200)]
    perf = VirtualPerformer(src, mounts, position_noise_mm=2.0, orientation_noise_deg=0.5,
                            seed=3)
    samples = [perf.sample(i * 0.01) for i in range(20)]
    errors = np.concatenate([s.position - [0.3, 0.0, 0.0] for s in samples])
    assert errors.std() == pytest.approx(0.002, rel=0.05)
    assert abs(errors.mean()) < 2e-4
    rv = np.concatenate([quat_to_rotvec(s.orientation) for s in samples])
    assert rv.std() == pytest.approx(np.radians(0.5), rel=0.05)
    again = VirtualPerformer(src, mounts, position_noise_mm=2.0, orientation_noise_deg=0.5,
                             seed=3).sample(0.0)
    np.testing.assert_array_equal(again.position, samples[0].position)


def test_dropouts_windows_rate_and_range():
    src = StaticSource([[0.2, 0, 0], [0.4, 0, 0], [2.0, 0, 0]], np.tile([1.0, 0, 0, 0], (3, 1)))
    mounts = [SensorMount(0), SensorMount(1), SensorMount(2)]
    perf = VirtualPerformer(src, mounts, dropouts=[(1, 0.5, 1.0)], max_range_m=1.5)
    assert perf.sample(0.2).valid.tolist() == [True, True, False]
    assert perf.sample(0.7).valid.tolist() == [True, False, False]
    assert perf.sample(1.0).valid.tolist() == [True, True, False]
    many = StaticSource(np.zeros((100, 3)), np.tile([1.0, 0, 0, 0], (100, 1)))
    perf = VirtualPerformer(many, [SensorMount(i) for i in range(100)], dropout_rate=0.1,
                            seed=1)
    lost = np.mean([~perf.sample(i * 0.01).valid for i in range(50)])
    assert lost == pytest.approx(0.1, abs=0.02)


def test_bad_mounts_are_rejected():
    with pytest.raises(ValueError):
        VirtualPerformer(random_track(segments=2), [SensorMount(2)])
    with pytest.raises(ValueError):
        VirtualPerformer(random_track(segments=2), [])
