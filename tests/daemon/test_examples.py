"""Every example rig in examples/ loads, validates and builds (no port is opened)."""

from __future__ import annotations

import pytest
from support import REPO

from mocapd.daemon.config import load_config
from mocapd.daemon.service import Service

EXAMPLES = REPO / "examples"
RIGS = sorted(p for p in EXAMPLES.glob("*.toml") if not p.name.endswith("-placement.toml"))

#: what each rig must contain: device model -> count, and sensors feeding the agent
EXPECTED = {
    "flock-12-birds.toml": ({"flock": 1}, 12),
    "flock-12-ports.toml": ({"flock": 12}, 12),
    "fastrak-3.toml": ({"fastrak": 3}, 12),
    "liberty-16.toml": ({"liberty": 1}, 16),
    "xsens-12-slcan.toml": ({"xsens-can": 1}, 12),
    "hydra.toml": ({"hydra": 1}, 2),
}


def test_every_expected_rig_is_shipped():
    assert sorted(p.name for p in RIGS) == sorted(EXPECTED)


@pytest.mark.parametrize("path", RIGS, ids=lambda p: p.name)
def test_example_loads_validates_and_builds(path):
    config = load_config(path)
    models, sensors = EXPECTED[path.name]
    counts: dict[str, int] = {}
    for d in config.devices:
        counts[d.model] = counts.get(d.model, 0) + 1
    assert counts == models
    service = Service(config)  # drivers, agents and actions built; nothing started
    try:
        assert set(service.devices) == {d.name for d in config.devices}
        for rt in service.agents.values():
            assert rt.consumers, "every example drives its agent from its devices"
            placed = sum(len(a.profile.sensors) for a in rt.consumers.values())
            assert placed == sensors
            fed = set().union(*(set(a.devices) for a in rt.consumers.values()))
            assert fed <= set(service.devices)
    finally:
        service.stop()


def test_per_bird_flock_has_one_master():
    config = load_config(EXAMPLES / "flock-12-ports.toml")
    masters = [d.name for d in config.devices if d.settings.get("master", True)]
    assert masters == ["bird1"]
    assert all(d.settings.get("group") is False for d in config.devices)


def test_xsens_rig_uses_slcan_at_one_megabit():
    device = load_config(EXAMPLES / "xsens-12-slcan.toml").device("xsens")
    assert device.link["interface"] == "slcan" and device.link["bitrate"] == 1_000_000
