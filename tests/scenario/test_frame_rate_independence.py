"""Equation 1 at any frame rate: a rendered scenario agrees across 30/60/120/480 Hz.

Fades take the time asked for (the remainder keeps the value held when the fade began,
not last frame's), and commands take effect at their own times, also between frames.
The weights sharing a DOF sum to 1 while an action is fully in, partial desired weights
included.
"""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.scenario.animate import render
from mocapd.scenario.script import load_scenario

RATES = (30, 60, 120, 480)

# Commands at times that fall between the frames of every rate but 480 Hz (and some
# between those too): fades from and to nothing, a cross-fade with partial weights,
# a priority takeover and its release, a weight change.
SCENARIO = """\
version = 1
duration = 4.0

[[agents]]
name = "bob"

[[agents.actions]]
name = "swing"
kind = "oscillate"
dofs = ["l_elbow_flexion", "l_shoulder_flexion"]
amplitude = 0.5
offset = 0.8
frequency = 0.7

[[agents.actions]]
name = "hold"
kind = "oscillate"
dofs = ["l_elbow_flexion"]
amplitude = 0.0
offset = 0.3

[[agents.actions]]
name = "jitter"
kind = "oscillate"
dofs = ["l_elbow_flexion"]
amplitude = 0.2
offset = 1.1
frequency = 2.3

[[timeline]]
time = 0.0137
action = "swing"
command = "start"
weight = 0.8
duration = 1.0

[[timeline]]
time = 1.2345
action = "swing"
command = "stop"
duration = 0.7

[[timeline]]
time = 1.2345
action = "hold"
command = "start"
weight = 1.0
duration = 0.7

[[timeline]]
time = 2.0011
action = "jitter"
command = "start"
priority = 1
weight = 0.6
duration = 0.45

[[timeline]]
time = 2.6007
action = "hold"
command = "modify"
weight = 0.4
duration = 0.3

[[timeline]]
time = 3.1003
action = "jitter"
command = "stop"
duration = 0.5
"""


@pytest.fixture(scope="module")
def renderings(tmp_path_factory):
    path = tmp_path_factory.mktemp("rates") / "rates.toml"
    path.write_text(SCENARIO)
    scenario = load_scenario(path)
    return {rate: render(scenario, rate=rate) for rate in RATES}


def test_the_rendered_curves_agree_at_every_rate(renderings, humanoid):
    dofs = [humanoid.dof_index(n) for n in ("l_elbow_flexion", "l_shoulder_flexion")]
    reference = renderings[30]
    for rate in RATES[1:]:
        other = renderings[rate]
        step = rate // 30
        common = other.dof[::step][: len(reference.times)]
        np.testing.assert_allclose(other.times[::step][: len(reference.times)],
                                   reference.times, atol=1e-12)
        np.testing.assert_allclose(common[:, dofs], reference.dof[:, dofs], rtol=0,
                                   atol=1e-6, err_msg=f"{rate} Hz against 30 Hz")


def test_a_fade_from_nothing_takes_the_time_asked_for(renderings, humanoid):
    """The 1 s fade of a still target reaches 90 % where the cubic step does (0.788 s)."""
    d = humanoid.dof_index("l_shoulder_flexion")
    rest = humanoid.rest_dof[d]
    for rate, r in renderings.items():
        t = r.times
        inside = (t > 0.0137) & (t < 1.0137)
        # the swing moves, so compare the blend with the model built from its own values
        tau = t[inside] - 0.0137
        s = np.clip(tau / 1.0, 0, 1)
        w = s * s * (3 - 2 * s)
        swing = 0.8 + 0.5 * np.sin(2 * np.pi * 0.7 * tau)
        np.testing.assert_allclose(r.dof[inside, d], (1 - w) * rest + w * swing, atol=1e-9,
                                   err_msg=f"{rate} Hz")


def test_shared_weights_sum_to_one_while_an_action_is_fully_in(tmp_path, humanoid):
    """A cross-fade from a partial weight (swing at 0.8 into hold at 1.0), a partial
    takeover by a higher priority and a weight change: the weights on the elbow sum to
    1 at every frame from the end of the first fade-in to the last command."""
    path = tmp_path / "sum.toml"
    path.write_text(SCENARIO)
    scenario = load_scenario(path)
    sums = []

    def on_frame(k, t, agent):
        if 1.02 <= t <= 3.6:
            total = 0.0
            for action in agent.actions.values():
                if action.running:
                    slot = np.nonzero(action.scope.dof == humanoid.dof_index(
                        "l_elbow_flexion"))[0]
                    if slot.size:
                        total += float(action.scope.effective[slot[0]])
            sums.append(total)

    render(scenario, rate=120, on_frame=on_frame, keep_frames=False)
    assert len(sums) > 300
    np.testing.assert_allclose(sums, 1.0, atol=1e-12)
