"""Action plugins: entry points of mocapd itself and of an out-of-tree package."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from support.plugin_install import installed_plugins

from mocapd import entry_groups
from mocapd.actions.oscillate import OscillateAction
from mocapd.animation import plugins
from mocapd.animation.action import SpecialisedAction
from mocapd.animation.agent import Agent


@pytest.fixture
def wave_plugin(tmp_path):
    with installed_plugins(tmp_path) as target:
        yield target


def test_shipped_actions_are_registered():
    classes = plugins.action_classes()
    for kind in ("oscillate", "breathing", "nod", "spin"):
        assert issubclass(classes[kind], SpecialisedAction)
        assert classes[kind].kind == kind
    assert plugins.action_class("oscillate") is OscillateAction
    described = plugins.describe_actions()
    assert described["nod"]["params"][0]["name"] == "dof"
    assert described["spin"]["modes"] == ["blended"]


def test_unknown_kind_lists_the_known_ones(skeleton):
    with pytest.raises(plugins.UnknownActionKind, match="unknown action kind 'moonwalk'") as err:
        plugins.create_action("moonwalk", "m", skeleton)
    assert "oscillate" in str(err.value) and "spin" in str(err.value)
    with pytest.raises(plugins.UnknownActionKind):
        Agent("h", skeleton).create_action("moonwalk")
    with pytest.raises(plugins.UnknownActionKind, match="unknown action kind"):
        plugins.action_class(["not", "a", "name"])


def test_out_of_tree_plugin_is_found_and_driven_by_an_agent(skeleton, wave_plugin):
    assert "wave" not in sys.modules
    assert "wave" in plugins.action_kinds()
    cls = plugins.action_classes()["wave"]
    assert cls.__module__ == "mocapd_wave_plugin"
    assert Path(sys.modules["mocapd_wave_plugin"].__file__).is_relative_to(wave_plugin)
    assert [p["name"] for p in cls.describe()["params"]] == ["rate", "low", "high"]

    agent = Agent("h", skeleton)
    wave = agent.create_action("wave", rate=2.0, low=0.2, high=1.0)
    assert wave.parts == {"R_L_ARM"}
    agent.start("wave", duration=0.0)
    elbow = skeleton.dof_index("r_elbow_flexion")
    values = np.array([agent.update(k * 0.01).dof[elbow] for k in range(51)])
    assert values.min() == pytest.approx(0.2) and values.max() == pytest.approx(1.0)
    agent.modify("wave", rate=1.0)  # its parameters go through the generic API
    assert wave.params["rate"] == 1.0


def test_a_broken_plugin_is_reported_not_fatal(tmp_path, monkeypatch, caplog):
    dist = tmp_path / "broken_plugin-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-plugin\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(
        "[mocapd.actions]\nghost = no_such_module_h2:Ghost\nplain = json:JSONDecoder\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(entry_groups, "_found", {})  # read again now, and after the test
    classes = plugins.action_classes()
    assert "ghost" not in classes and "plain" not in classes and "nod" in classes
    assert "ghost" in caplog.text and "not an Action subclass" in caplog.text
    with pytest.raises(plugins.UnknownActionKind, match="cannot be loaded"):
        plugins.action_class("ghost")


def test_entry_points_are_read_once_per_process(skeleton, monkeypatch):
    reads = []
    real = plugins.entry_points

    def counting(**kwargs):
        reads.append(kwargs)
        return real(**kwargs)

    monkeypatch.setattr(plugins, "entry_points", counting)
    plugins.refresh()
    agent = Agent("h", skeleton)
    for k in range(5):
        agent.create_action("oscillate", f"o{k}", parts=["HEAD"])
    plugins.describe_actions()
    assert len(reads) == 1
    plugins.refresh()
    agent.create_action("oscillate", "again", parts=["HEAD"])
    assert len(reads) == 2
