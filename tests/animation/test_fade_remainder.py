"""Fading out to nothing keeps the remainder on the previous value (Equation 1), which a
moving signal tells apart from normalising the fading weight back to 1."""

import numpy as np
import pytest

from mocapd.animation.agent import Agent

DT = 1 / 120


def test_fade_out_of_a_moving_signal_follows_equation_1(skeleton):
    agent = Agent("h", skeleton)
    agent.create_action("oscillate", "osc", dofs=["head_flexion"], amplitude=0.4,
                        frequency=1.0)
    d = skeleton.dof_index("head_flexion")
    agent.start("osc", duration=0.0)
    t = 0.0
    for _ in range(60):
        agent.update(t)
        t += DT
    agent.stop("osc", duration=1.0)
    previous = agent.posture.dof[d]
    checked = 0
    action = agent.actions["osc"]
    while action.running:
        posture = agent.update(t)
        t += DT
        if not action.running:
            break
        w = float(action.scope.effective[0])
        theta = float(action.scope.values[0])
        assert posture.dof[d] == pytest.approx((1 - w) * previous + w * theta, abs=1e-12)
        if 0.05 < w < 0.95:
            checked += 1
            assert abs(posture.dof[d] - theta) > 1e-6   # not normalised back to theta
        previous = posture.dof[d]
    assert checked > 50
    held = agent.update(t + 0.5).dof[d]
    assert held == pytest.approx(previous)                # nothing left: the value holds
    assert np.isfinite(held)
