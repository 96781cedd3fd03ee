"""Fading out to nothing keeps the remainder on the value the DOF had when the fade
began (Equation 1's remainder, held), which a moving signal tells apart from
normalising the fading weight back to 1 and from feeding back the previous frame."""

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
    held = None
    checked = 0
    action = agent.actions["osc"]
    while action.running:
        posture = agent.update(t)
        t += DT
        if not action.running:
            break
        w = float(action.scope.effective[0])
        theta = float(action.scope.values[0])
        if held is None:  # the fade's first frame: still fully driven
            assert w == 1.0
            held = theta
        assert posture.dof[d] == pytest.approx((1 - w) * held + w * theta, abs=1e-12)
        if 0.05 < w < 0.95 and abs(theta - held) > 1e-3:
            checked += 1
            assert abs(posture.dof[d] - theta) > 1e-6   # not normalised back to theta
    assert checked > 40
    after = agent.update(t + 0.5).dof[d]
    assert after == pytest.approx(held)                 # nothing left: the value holds
    assert np.isfinite(after)
