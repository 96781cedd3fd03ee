"""The live-mocap availability counts its changes (``counts_changes``): the agent, which
then caches its blend weights by ``generation``, sees every change of availability.

Two agents play the same performer, sensors lost and found again (overlapping, and one
lost twice), the action's weight modified mid-fade: one with the availability as it is
(the agent's generation cache), one with a subclass that does not count its changes (the
agent compares the identities of ``current`` and ``presence`` each frame, as before).
Postures and effective weights must be the same to the bit, every frame.
"""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.animation.agent import Agent
from mocapd.drivers.frame import SensorFrame
from mocapd.evaluation.segment_poses import segment_poses
from mocapd.mocap.availability import AvailabilityTrajectory
from mocapd.mocap.placement import load_profile
from mocapd.models.humanoid import build_humanoid
from mocapd.rotations import rotvec_to_quat
from mocapd.simulators.performer import SensorMount, VirtualPerformer, z_down_transmitter
from mocapd.simulators.source import TrackSource

RATE = 100.0


class _Uncounted(AvailabilityTrajectory):
    """The availability as the agent saw it before: not said to count its changes."""

    __slots__ = ()
    counts_changes = False


@pytest.fixture(scope="module")
def skeleton():
    return build_humanoid(1.75)


def _performer(skeleton, segments, dropouts):
    rng = np.random.default_rng(5)
    t = np.arange(0.0, 5.0, 1.0 / RATE)
    dof = np.tile(skeleton.rest_dof, (len(t), 1))
    gm = np.tile(skeleton.rest_gm, (len(t), 1, 1))
    tau = np.clip(t - 1.0, 0.0, None)
    for name in ("l_shoulder", "r_shoulder", "l_elbow", "r_elbow", "l_knee", "neck_lower"):
        joint = skeleton.joint(name)
        lim = skeleton.dof_limits[joint.dofs]
        mid, half = lim.mean(axis=1), 0.3 * (lim[:, 1] - lim[:, 0]) / 2
        freq = rng.uniform(0.3, 1.2, len(joint.dofs))
        dof[:, joint.dofs] = np.minimum(tau, 0.5)[:, None] * 2 * (
            mid + half * np.sin(2 * np.pi * freq * tau[:, None]))
    pos, quat = segment_poses(skeleton, dof, gm, segments)
    mounts = [SensorMount(i, rotvec_to_quat(rng.normal(0, 1.0, 3)), rng.normal(0, 0.05, 3))
              for i in range(len(segments))]
    p_wt, q_wt = z_down_transmitter((0.0, 2.2, -1.0))
    perf = VirtualPerformer(TrackSource(t, pos, quat, loop=False), mounts,
                            transmitter_position=p_wt, transmitter_orientation=q_wt,
                            dropouts=dropouts)
    return t, perf


def _frame(seq, sample, t):
    return SensorFrame(device="tracker", sequence=seq, position=sample.position,
                       orientation=sample.orientation, valid=sample.valid,
                       received_ns=int(t * 1e9), decoded_ns=int(t * 1e9))


def _run(skeleton, segments, t, perf, counted: bool):
    agent = Agent("performer", skeleton)
    # (carry off: the head's 20 ms dropout is then lost and held, not carried)
    action = agent.create_action("live-mocap", "live", fade=0.2, tracker_axes=("+z", "-x", "-y"),
                                 tracker_origin=(0.0, 2.2, -1.0), carry=False)
    if not counted:
        action.scope.trajectory.__class__ = _Uncounted
    cal = action.calibrate(window_s=0.5)
    i = 0
    while cal.result is None:
        action.feed(_frame(i, perf.sample(t[i]), t[i]))
        i += 1
    agent.start("live", duration=0.1, t=t[i])
    out = []
    for k in range(i, len(t)):
        if abs(t[k] - 2.55) < 0.5 / RATE:
            agent.modify("live", weight=0.5, duration=0.3, t=t[k])
        if abs(t[k] - 3.6) < 0.5 / RATE:
            agent.modify("live", weight=1.0, duration=0.0, t=t[k])
        action.feed(_frame(k, perf.sample(t[k]), t[k]))
        posture = agent.update(t[k])
        out.append((posture.dof.copy(), posture.gm.copy(), action.scope.effective.copy(),
                    action.scope.gm_effective, agent.effective_weights(),
                    tuple(action.flags.get("lost_sensors", ()))))
    return agent, out


def test_the_agent_sees_every_change_of_availability(skeleton):
    segments = load_profile("default-12").segments
    forearm, shank, head = (segments.index(s) for s in ("l_forearm", "r_shank", "head"))
    # lost and found again, overlapping; the forearm twice, the second time mid-fade
    dropouts = [(forearm, 2.0, 2.4), (shank, 2.3, 3.0), (forearm, 2.5, 2.9),
                (head, 3.5, 3.52)]
    t, perf = _performer(skeleton, segments, dropouts)
    counted_agent, counted = _run(skeleton, segments, t, perf, counted=True)
    _, reference = _run(skeleton, segments, t, perf, counted=False)
    assert counted_agent._layout.counted          # the generation cache is in use
    assert len(counted) == len(reference)
    lost_seen = set()
    for a, b in zip(counted, reference, strict=True):
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
        np.testing.assert_array_equal(a[2], b[2])
        assert a[3] == b[3] and a[4] == b[4] and a[5] == b[5]
        lost_seen.update(a[5])
    assert lost_seen == {"l_forearm", "r_shank", "head"}
    # the forearm's parts faded out and back in: the weights did change
    weights = np.array([w[2].min() for w in counted])
    assert weights.min() == 0.0 and weights[-1] == 1.0


def test_generation_counts_every_replacement_of_the_products():
    trajectory = AvailabilityTrajectory(4, fade_s=0.1)
    trajectory.retarget(1.0, 0.0, 0.0)
    seen = {(trajectory.generation, id(trajectory.current), id(trajectory.presence))}
    trajectory.value(0.0)
    t = 0.0
    for available in ([True, False, True, True], [True, True, True, True]):
        trajectory.set_available(np.array(available))
        for _ in range(8):
            t += 0.02
            before = (trajectory.generation, trajectory.current, trajectory.presence)
            trajectory.value(t)
            replaced = trajectory.current is not before[1] or \
                trajectory.presence is not before[2]
            assert (trajectory.generation != before[0]) == replaced
            seen.add((trajectory.generation, id(trajectory.current), id(trajectory.presence)))
    assert len(seen) > 8
