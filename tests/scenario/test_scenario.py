"""Scenario files: a good file renders; every error names file, line and key."""

from pathlib import Path

import numpy as np
import pytest

from mocapd.io.bvh import write_bvh
from mocapd.models.humanoid import build_humanoid
from mocapd.scenario.animate import render
from mocapd.scenario.script import (
    ScenarioError,
    check_timeline,
    load_scenario,
    play,
    shipped_scenarios,
)

GOOD = """\
version = 1
description = "a test"
rate = 60

[[agents]]
name = "bob"
height = 1.8

[[agents.actions]]
name = "wave"
kind = "oscillate"
dofs = ["l_elbow_flexion"]
amplitude = 0.5
offset = 0.8
frequency = 1.0

[[agents.actions]]
name = "breathe"
kind = "breathing"

[[agents.actions]]
name = "nod"
kind = "nod"

[[timeline]]
time = 0.0
action = "breathe"
command = "start"
duration = 0.2

[[timeline]]
time = 0.5
action = "wave"
command = "start"
duration = 0.25

[[timeline]]
time = 1.0
action = "nod"
command = "start"
priority = 2

[[timeline]]
time = 1.5
action = "wave"
command = "modify"
params = { frequency = 2.0 }

[[timeline]]
time = 2.0
action = "wave"
command = "stop"
duration = 0.5
"""


def _write(tmp_path: Path, text: str, name: str = "scenario.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _line(text: str, needle: str, occurrence: int = 1) -> int:
    """1-based line of the ``occurrence``-th line containing ``needle``."""
    seen = 0
    for number, line in enumerate(text.splitlines(), 1):
        if needle in line:
            seen += 1
            if seen == occurrence:
                return number
    raise AssertionError(f"{needle!r} not in the text")


def _errors(tmp_path: Path, text: str, check_rate: float | None = None):
    path = _write(tmp_path, text)
    with pytest.raises(ScenarioError) as err:
        scenario = load_scenario(path)
        check_timeline(scenario, check_rate or scenario.rate)
    for e in err.value.errors:
        assert e.file == str(path)
    return err.value.errors


def _only_error(tmp_path: Path, text: str, check_rate: float | None = None):
    errors = _errors(tmp_path, text, check_rate)
    assert len(errors) == 1, [str(e) for e in errors]
    return errors[0]


def test_a_good_file_loads_and_renders(tmp_path):
    scenario = load_scenario(_write(tmp_path, GOOD))
    assert scenario.description == "a test" and scenario.rate == 60
    assert [a.name for a in scenario.agents] == ["bob"]
    assert scenario.agents[0].skeleton.extras["height"] == 1.8
    assert [c.command for c in scenario.timeline] == ["start", "start", "start", "modify",
                                                      "stop"]
    # no duration given: the last transition's end plus one second
    assert scenario.duration == pytest.approx(2.5 + 1.0)
    check_timeline(scenario, 60)
    result = render(scenario)
    assert result.n_frames == 3.5 * 60 + 1 and result.dof.shape == (211, 128)
    elbow = scenario.agents[0].skeleton.dof_index("l_elbow_flexion")
    # before the start the elbow is at rest; fully in, it follows the sinusoid
    assert result.dof[30, elbow] == 0.0
    t = result.times[60]  # 1.0 s: activated at 0.5 s, transition over at 0.75 s
    assert result.dof[60, elbow] == pytest.approx(0.8 + 0.5 * np.sin(2 * np.pi * (t - 0.5)))
    assert result.spans["wave"].first == pytest.approx(0.5 + 1 / 60)
    assert result.spans["nod"].peak == pytest.approx(1.0)
    assert np.isfinite(result.gm).all()


@pytest.mark.parametrize("name", ["demo", "clip-wave", "clip-sway"])
def test_shipped_scenarios_load_and_check(name):
    assert name in shipped_scenarios()
    scenario = load_scenario(name)
    check_timeline(scenario, scenario.rate)
    check_timeline(scenario, 120)


def test_syntax_error_has_the_line(tmp_path):
    text = GOOD.replace('kind = "breathing"', 'kind = breathing')
    error = _only_error(tmp_path, text)
    assert error.line == _line(text, "kind = breathing")


def test_unknown_kind_lists_the_known_ones(tmp_path):
    text = GOOD.replace('kind = "breathing"', 'kind = "breathe"')
    error = _only_error(tmp_path, text)
    assert error.key == "agents[0].actions[1].kind"
    assert error.line == _line(text, 'kind = "breathe"')
    assert "unknown action kind 'breathe'" in error.message
    for kind in ("breathing", "keyframe", "oscillate", "nod", "spin"):
        assert kind in error.message


def test_bad_parameter_type(tmp_path):
    text = GOOD.replace("amplitude = 0.5", 'amplitude = "large"')
    error = _only_error(tmp_path, text)
    assert error.key == "agents[0].actions[0].amplitude"
    assert error.line == _line(text, 'amplitude = "large"')
    assert "must be a number" in error.message


def test_parameter_out_of_range_and_unknown_parameter(tmp_path):
    text = GOOD.replace("amplitude = 0.5", "amplitude = 9.0\namplitud = 1.0")
    errors = _errors(tmp_path, text)
    by_key = {e.key: e for e in errors}
    assert set(by_key) == {"agents[0].actions[0].amplitude", "agents[0].actions[0].amplitud"}
    assert "<= 3.14" in by_key["agents[0].actions[0].amplitude"].message
    unknown = by_key["agents[0].actions[0].amplitud"]
    assert unknown.line == _line(text, "amplitud = 1.0")
    assert "unknown parameter" in unknown.message and "amplitude" in unknown.message


def test_times_out_of_order(tmp_path):
    text = GOOD.replace("time = 1.0", "time = 0.2")
    error = _only_error(tmp_path, text)
    assert error.key == "timeline[2].time"
    assert error.line == _line(text, "time = 0.2")
    assert "before the previous command's 0.5 s" in error.message


def test_unknown_action_in_the_timeline(tmp_path):
    text = GOOD.replace('action = "nod"', 'action = "shake"')
    error = _only_error(tmp_path, text)
    assert error.key == "timeline[2].action"
    assert error.line == _line(text, 'action = "shake"')
    assert "no action 'shake'" in error.message and "wave, breathe, nod" in error.message


def test_stop_of_an_action_never_started(tmp_path):
    text = GOOD + '\n[[timeline]]\ntime = 3.0\naction = "breathe"\ncommand = "stop"\n' \
        '\n[[timeline]]\ntime = 3.0\naction = "breathe"\ncommand = "stop"\n'
    text = text.replace('[[timeline]]\ntime = 0.0\naction = "breathe"\ncommand = "start"\n'
                        'duration = 0.2\n\n', "")
    errors = _errors(tmp_path, text)
    assert [e.key for e in errors] == ["timeline[4]", "timeline[5]"]
    assert errors[0].line == _line(text, "[[timeline]]", 5)
    assert "t = 3.0000 s" in errors[0].message
    assert "cannot stop before it starts" in errors[0].message


def test_conflict_is_an_error_with_time_and_parts(tmp_path):
    text = GOOD.replace('dofs = ["l_elbow_flexion"]', 'dofs = ["head_flexion"]') \
        .replace("priority = 2", "priority = 0")
    error = _only_error(tmp_path, text)
    assert error.key == "timeline[2]" and error.line == _line(text, "[[timeline]]", 3)
    assert "t = 1.0000 s" in error.message and "body parts HEAD" in error.message
    assert "held by 'wave'" in error.message
    # with a higher priority the nod takes the head over: no error
    scenario = load_scenario(_write(tmp_path, text.replace("priority = 0", "priority = 1")))
    check_timeline(scenario, 60)


TWO_ON_THE_HEAD = """
[[agents]]
name = "a"
[[agents.actions]]
name = "first"
kind = "oscillate"
dofs = ["head_flexion"]
[[agents.actions]]
name = "second"
kind = "oscillate"
dofs = ["head_rotation"]
[[timeline]]
time = 0.0
action = "first"
command = "start"
[[timeline]]
time = 1.0
action = "first"
command = "stop"
duration = 0.5
[[timeline]]
time = SECOND
action = "second"
command = "start"
"""


def test_the_conflict_check_follows_the_actions_states(tmp_path):
    # a stopping action holds nothing: the second may start during the fade-out
    scenario = load_scenario(_write(tmp_path, TWO_ON_THE_HEAD.replace("SECOND", "1.2")))
    check_timeline(scenario, 60)
    # ... but not while the first is still active
    head, first_stop, second_start = TWO_ON_THE_HEAD.replace("SECOND", "0.95") \
        .rsplit("[[timeline]]", 2)
    text = "[[timeline]]".join([head, second_start, first_stop])
    error = _only_error(tmp_path, text.replace("time = 1.0", "time = 1.0\n"))
    assert error.key == "timeline[1]" and "t = 0.9500 s" in error.message
    assert "body parts HEAD" in error.message and "held by 'first'" in error.message


def test_all_errors_of_a_file_are_reported_together(tmp_path):
    text = GOOD.replace('kind = "breathing"', 'kind = "breathe"') \
        .replace("amplitude = 0.5", "amplitude = true").replace("time = 2.0", "time = -1")
    errors = _errors(tmp_path, text)
    keys = {e.key for e in errors}
    assert {"agents[0].actions[1].kind", "agents[0].actions[0].amplitude",
            "timeline[4].time"} <= keys
    assert all(e.line for e in errors)


def test_modify_parameters_are_checked(tmp_path):
    text = GOOD.replace("params = { frequency = 2.0 }", "params = { dofs = [\"head_flexion\"] }")
    error = _only_error(tmp_path, text)
    assert error.key == "timeline[3].params.dofs" and "fixed at creation" in error.message
    assert error.line == _line(text, "params = {")
    text = GOOD.replace("params = { frequency = 2.0 }", "params = { frequency = \"x\" }")
    error = _only_error(tmp_path, text)
    assert error.key == "timeline[3].params.frequency"
    text = GOOD.replace("params = { frequency = 2.0 }", "duration = 1.0")
    errors = _errors(tmp_path, text)
    assert {e.key for e in errors} == {"timeline[3]", "timeline[3].duration"}


def test_command_keys_are_checked(tmp_path):
    text = GOOD.replace('command = "stop"\nduration = 0.5', 'command = "stop"\nweight = 0.5')
    error = _only_error(tmp_path, text)
    assert error.key == "timeline[4].weight" and "not a key of a stop command" in error.message
    text = GOOD.replace('command = "stop"', 'command = "halt"')
    error = _only_error(tmp_path, text)
    assert error.key == "timeline[4].command" and "start, stop, modify" in error.message
    text = GOOD.replace("priority = 2", "priority = 1.5")
    assert _only_error(tmp_path, text).key == "timeline[2].priority"
    text = GOOD.replace('kind = "nod"', 'kind = "spin"').replace("priority = 2",
                                                                 'mode = "added"')
    error = _only_error(tmp_path, text)
    assert error.key == "timeline[2].mode" and "supports mode(s) blended" in error.message


def test_unknown_keys_are_refused(tmp_path):
    text = GOOD.replace('description = "a test"', 'descripton = "a test"')
    error = _only_error(tmp_path, text)
    assert error.key == "descripton" and error.line == 2
    text = GOOD.replace("height = 1.8", "height = 1.8\ncolour = \"red\"")
    error = _only_error(tmp_path, text)
    assert error.key == "agents[0].colour"


def test_object_agents_and_several_agents(tmp_path):
    text = GOOD + """
[[agents]]
name = "box"
skeleton = "box"

[[agents.actions]]
name = "lid"
kind = "oscillate"
dofs = ["lid_opening"]
offset = 1.0
amplitude = 0.3
"""
    errors = _errors(tmp_path, text)
    assert {e.key for e in errors} == {f"timeline[{i}].agent" for i in range(5)}
    assert "several agents (bob, box)" in errors[0].message
    fixed = text.replace("[[timeline]]\n", '[[timeline]]\nagent = "bob"\n') + """
[[timeline]]
time = 2.0
agent = "box"
action = "lid"
command = "start"
"""
    scenario = load_scenario(_write(tmp_path, fixed))
    assert scenario.agent("box").skeleton.name == "box"
    lid = scenario.agent("box").skeleton.dof_index("lid_opening")
    result = render(scenario, rate=30, agent="box")
    assert result.dof[-1, lid] != 0.0 and result.dof[0, lid] == 0.0
    bad = fixed.replace('agent = "box"\naction', 'agent = "crate"\naction')
    error = _only_error(tmp_path, bad)
    assert error.key == "timeline[5].agent" and "no agent 'crate'" in error.message
    bad = fixed.replace('skeleton = "box"', 'skeleton = "crate"')
    errors = _errors(tmp_path, bad)
    assert errors[0].key == "agents[1].skeleton" and "shipped: " in errors[0].message
    bad = fixed.replace('skeleton = "box"', 'skeleton = "box"\nheight = 2.0')
    assert _only_error(tmp_path, bad).key == "agents[1].height"


def test_keyframe_clip_relative_to_the_scenario(tmp_path, monkeypatch):
    human = build_humanoid(1.75)
    (tmp_path / "clips").mkdir()
    dof = np.tile(human.rest_dof, (3, 1))
    dof[:, human.dof_index("head_rotation")] = [0.0, 0.2, 0.4]
    write_bvh(tmp_path / "clips" / "look.bvh", human, dof, human.rest_gm, 0.5)
    text = """
[[agents]]
name = "a"
[[agents.actions]]
name = "look"
kind = "keyframe"
clip = "clips/look.bvh"
[[timeline]]
time = 0.0
action = "look"
command = "start"
duration = 0.0
"""
    path = _write(tmp_path, text)
    monkeypatch.chdir("/")
    result = render(load_scenario(path), rate=2, duration=1.0)
    np.testing.assert_allclose(result.dof[:, human.dof_index("head_rotation")],
                               [0.0, 0.2, 0.4], atol=1e-9)
    missing = text.replace("clips/look.bvh", "clips/nope.bvh")
    error = _only_error(tmp_path, missing)
    assert error.key == "agents[0].actions[0].clip"
    assert error.line == _line(missing, "clip = ")
    assert "no clip file" in error.message


def test_a_command_between_frames_takes_effect_at_its_own_time(tmp_path):
    text = GOOD.replace("time = 0.5", "time = 0.251")
    scenario = load_scenario(_write(tmp_path, text))
    for _, t, agents in play(scenario, rate=120, duration=0.3):
        if abs(t - 0.25) < 1e-9:
            assert agents["bob"].action("wave").activated_at is None
    assert agents["bob"].action("wave").activated_at == pytest.approx(0.251, abs=1e-12)


def test_missing_file_and_empty_scenario(tmp_path):
    with pytest.raises(ScenarioError, match="no such file or shipped scenario"):
        load_scenario(tmp_path / "nothing.toml")
    error = _only_error(tmp_path, "version = 1\n")
    assert error.key == "agents" and "at least one" in error.message
    error = _only_error(tmp_path, GOOD.replace("version = 1", "version = 7"))
    assert error.key == "version" and error.line == 1


def test_non_finite_numbers_are_errors(tmp_path):
    text = GOOD.replace("rate = 60", "rate = 60\nduration = nan").replace(
        "duration = 0.25", "duration = inf")
    errors = _errors(tmp_path, text)
    assert {e.key for e in errors} == {"duration", "timeline[1].duration"}
    assert all("must be finite" in e.message for e in errors)


def test_render_can_stream_without_keeping_frames(tmp_path):
    scenario = load_scenario(_write(tmp_path, GOOD))
    seen = []
    result = render(scenario, rate=20, keep_frames=False,
                    on_frame=lambda k, t, agent: seen.append((k, agent.posture.dof.copy())))
    assert result.n_frames == len(seen) == 71 and result.dof.shape == (1, 128)
    np.testing.assert_array_equal(result.dof[0], seen[-1][1])
    assert result.duration == pytest.approx(3.5)


def test_object_agent_from_a_file_next_to_the_scenario(tmp_path):
    from importlib import resources

    box = (resources.files("mocapd.data") / "objects" / "box.toml").read_text()
    (tmp_path / "props").mkdir()
    (tmp_path / "props" / "chest.toml").write_text(box.replace('name = "box"',
                                                               'name = "chest"', 1))
    text = '[[agents]]\nname = "c"\nskeleton = "props/chest.toml"\n'
    scenario = load_scenario(_write(tmp_path, text))
    assert scenario.agents[0].skeleton.name == "chest"
