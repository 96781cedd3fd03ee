"""Location modes (paper 4.1, Figures 8-10): Default, Offset Adjust, Dynamic Adjust.

Two straight-line movers stand in for "walk" and "a keyframe recorded elsewhere": each
writes absolute placements along a line from its own start point, facing its direction.
The agent walks from S to C; then a motion recorded at A, heading for B, takes over.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from support.section4 import DT, TO_B, A, C, LineMover, nested, walk_then_keyframe

from mocapd.animation.action import ActionParameterError
from mocapd.animation.agent import Agent
from mocapd.animation.location import floor_motion, heading


def test_default_mode_slides_to_the_recorded_location(skeleton):
    """Figure 8: the agent leaves C for A (it slides) and then moves toward B."""
    times, path = walk_then_keyframe(skeleton, "default")
    end = path[-1]
    np.testing.assert_allclose(end[[0, 2]], (A + TO_B * 2.0)[[0, 2]], atol=1e-9)
    # during the 0.5 s transition it covers the C -> A distance: a slide far faster
    # than either motion (1 m/s)
    during = (times > 2.0) & (times < 2.5)
    speeds = np.linalg.norm(np.diff(path[during], axis=0), axis=1) / DT
    assert speeds.max() > 5.0


def test_offset_mode_starts_where_the_agent_is_and_heads_for_b_prime(skeleton):
    """Figure 8, Offset Adjust: from C toward B' = C + (B - A), turned to the agent's
    heading (the walk faced +Z, the recording +X)."""
    _, path = walk_then_keyframe(skeleton, "offset")
    turn = heading(np.eye(4)) - math.atan2(TO_B[0], TO_B[2])  # walk's heading - recording's
    direction = np.array([math.sin(turn + math.pi / 2), 0.0, math.cos(turn + math.pi / 2)])
    np.testing.assert_allclose(path[-1][[0, 2]], (C + 2.0 * direction)[[0, 2]], atol=1e-9)
    speeds = np.linalg.norm(np.diff(path, axis=0), axis=1) / DT
    assert speeds.max() < 1.0 + 1e-6  # never faster than the motions: no slide


def test_dynamic_mode_is_coherent_from_c(skeleton):
    _, path = walk_then_keyframe(skeleton, "dynamic")
    speeds = np.linalg.norm(np.diff(path, axis=0), axis=1) / DT
    assert speeds.max() < 1.0 + 1e-6
    # it ends where the offset mode does: from C, two metres along the agent's heading
    _, offset_path = walk_then_keyframe(skeleton, "offset")
    np.testing.assert_allclose(path[-1], offset_path[-1], atol=1e-6)


def test_offset_mode_drifts_back_after_a_nested_action_dynamic_does_not(skeleton):
    """Offset: once the inner action ends, the agent slides back onto the outer's
    offset path (the drift of Figure 9, here about 7 m in 0.3 s). Dynamic: it carries on
    from where the inner action left it."""
    times, offset_path = nested(skeleton, "offset")
    _, dynamic_path = nested(skeleton, "dynamic")
    after = (times > 3.0) & (times < 3.6)
    drift = np.linalg.norm(np.diff(offset_path[after], axis=0), axis=1).sum()
    carried = np.linalg.norm(np.diff(dynamic_path[after], axis=0), axis=1).sum()
    # the inner action took the agent to (4..7, -2): offset pulls it back across that
    assert drift > 5.0
    assert 0.6 - 1e-6 < carried < 0.9  # 0.6 s at 1 to 1.5 m/s (the inner fading out)
    # dynamic: once the inner (absolute) action has let go, the per-frame location
    # step changes smoothly (no slide, no jump)
    steps = np.diff(dynamic_path[times >= 3.0], axis=0)
    assert np.abs(np.diff(steps, axis=0)).max() < 0.002


def test_floor_motion_maps_a_placement_onto_another_in_the_floor_plane():
    rng = np.random.default_rng(3)
    for _ in range(20):
        a, b = np.eye(4), np.eye(4)
        for m in (a, b):
            yaw = rng.uniform(-np.pi, np.pi)
            m[:3, :3] = [[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0],
                         [-math.sin(yaw), 0, math.cos(yaw)]]
            m[:3, 3] = rng.normal(size=3)
        moved = floor_motion(b, a) @ a
        np.testing.assert_allclose(moved[[0, 2], 3], b[[0, 2], 3], atol=1e-12)
        assert moved[1, 3] == pytest.approx(a[1, 3])  # its own height kept
        assert math.remainder(heading(moved) - heading(b), 2 * math.pi) == pytest.approx(
            0.0, abs=1e-12)


def test_a_location_mode_needs_an_action_that_drives_the_location(skeleton):
    agent = Agent("h", skeleton)
    agent.create_action("oscillate", "arm", parts=["L_U_ARM"])
    with pytest.raises(ActionParameterError, match="does not drive the location"):
        agent.start("arm", location="offset")
    with pytest.raises(ActionParameterError, match="unknown location mode 'sideways'"):
        agent.start("arm", location="sideways")


@pytest.mark.parametrize(("kind", "params"), [
    ("walk", {}),
    ("spin", {"speed": 0.5}),
    ("keyframe", {"clip": "sway"}),
])
def test_every_shipped_location_driver_takes_a_location_mode(skeleton, kind, params):
    """Started over a walk that took the agent away from the origin, each one starts
    from where the agent is in dynamic mode (no slide back to its own placement)."""
    agent = Agent("h", skeleton)
    agent.add_action(LineMover("away", skeleton, start=(4.0, 0.0, 4.0),
                               velocity=(0.0, 0.0, 1.0)))
    agent.create_action(kind, "it", **params)
    agent.start("away", duration=0.0, t=0.0)
    for k in range(61):
        agent.update(k * DT)
    here = agent.posture.gm[:3, 3].copy()
    agent.stop("away", duration=0.3, t=61 * DT)
    agent.start("it", duration=0.3, t=61 * DT, location="dynamic")
    path = [agent.update(k * DT).gm[:3, 3].copy() for k in range(61, 181)]
    steps = np.linalg.norm(np.diff(np.array(path), axis=0), axis=1) / DT
    assert steps.max() < 3.0                      # no slide back to the origin
    assert np.linalg.norm(path[0][[0, 2]] - here[[0, 2]]) < 0.1
