"""The daemon configuration: defaults, and every kind of error located at file, line, key."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from mocapd.daemon.config import (
    DEFAULT_CONTROL,
    DEFAULT_PUBLISH,
    load_config,
    parse_config,
)
from mocapd.protocol.security import make_keys
from mocapd.tomlsource import TomlError

DEVICE = """
[[devices]]
name = "flock"
model = "flock"
[devices.link]
port = "/dev/ttyUSB0"
[devices.settings]
birds = 12
"""

AGENT = """
[[agents]]
name = "alice"
[[agents.actions]]
kind = "live-mocap"
name = "live"
[agents.actions.params]
devices = ["flock"]
"""


def _write(tmp_path: Path, text: str, name: str = "rig.toml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    return path


def _error(tmp_path: Path, text: str) -> TomlError:
    path = _write(tmp_path, text)
    with pytest.raises(TomlError) as info:
        load_config(path)
    assert info.value.file == str(path)
    return info.value


def _line_of(text: str, needle: str) -> int:
    for number, line in enumerate(textwrap.dedent(text).splitlines(), 1):
        if needle in line:
            return number
    raise AssertionError(needle)


def test_minimal_config_takes_the_documented_defaults(tmp_path):
    cfg = load_config(_write(tmp_path, DEVICE + AGENT))
    d = cfg.daemon
    assert (d.control, d.publish) == (DEFAULT_CONTROL, DEFAULT_PUBLISH)
    assert d.control == "tcp://127.0.0.1:7700" and d.publish == "tcp://127.0.0.1:7701"
    assert d.rate == 60.0 and d.status_interval == 1.0
    assert d.publish_joints and d.publish_sensors and d.curve_keys is None
    dev = cfg.device("flock")
    assert dev.model == "flock" and dev.settings == {"birds": 12}
    assert dev.link == {"port": "/dev/ttyUSB0"} and dev.watchdog == 2.0 and dev.record is None
    agent = cfg.agent("alice")
    assert agent.skeleton.type == "humanoid" and agent.skeleton.height == 1.75
    action = agent.actions[0]
    assert (action.kind, action.name, action.start, action.weight) == ("live-mocap", "live",
                                                                       False, 1.0)
    assert agent.fed_by == {"flock"}


def test_a_single_device_is_the_live_actions_default(tmp_path):
    cfg = load_config(_write(tmp_path, DEVICE + """
        [[agents]]
        name = "alice"
        [[agents.actions]]
        kind = "live-mocap"
        """))
    assert cfg.agent("alice").actions[0].params["devices"] == ["flock"]
    assert cfg.agent("alice").actions[0].name == "live-mocap"


def test_relative_paths_are_relative_to_the_config_file(tmp_path):
    text = DEVICE.replace('birds = 12', 'birds = 12\n') + """
        [[agents]]
        name = "alice"
        calibration = "cal/alice.json"
        """
    text = text.replace('model = "flock"', 'model = "flock"\nrecord = "caps/flock.mcr"')
    cfg = load_config(_write(tmp_path, text))
    assert cfg.agent("alice").calibration == tmp_path.resolve() / "cal" / "alice.json"
    assert cfg.device("flock").record == tmp_path.resolve() / "caps" / "flock.mcr"


def test_toml_syntax_error_names_file_and_line(tmp_path):
    text = DEVICE + "\n[daemon\nrate = 3\n"
    err = _error(tmp_path, text)
    assert err.line == _line_of(text, "[daemon")


@pytest.mark.parametrize("extra, key, needle", [
    ("[daemon]\ncolour = 3\n", "daemon.colour", "colour"),
    ("[daemon]\nrate = \"fast\"\n", "daemon.rate", "rate ="),
    ("[daemon]\nrate = 0.0\n", "daemon.rate", "rate ="),
    ("[daemon]\npublish_joints = 1\n", "daemon.publish_joints", "publish_joints"),
])
def test_daemon_table_errors(tmp_path, extra, key, needle):
    text = extra + DEVICE + AGENT
    err = _error(tmp_path, text)
    assert err.key == key
    assert err.line == _line_of(text, needle)


def test_unknown_key_in_a_device(tmp_path):
    text = DEVICE.replace('model = "flock"', 'model = "flock"\nspeed = 3') + AGENT
    err = _error(tmp_path, text)
    assert err.key == "devices[0].speed" and err.line == _line_of(text, "speed")
    assert "unknown key" in err.message


def test_unknown_model_lists_the_known_ones(tmp_path):
    text = DEVICE.replace('model = "flock"', 'model = "flok"') + AGENT
    err = _error(tmp_path, text)
    assert err.key == "devices[0].model" and err.line == _line_of(text, "flok")
    for model in ("flock", "fastrak", "liberty", "xsens-can", "hydra"):
        assert model in err.message


def test_driver_settings_are_validated_by_the_driver(tmp_path):
    text = DEVICE.replace("birds = 12", "birds = 40") + AGENT
    err = _error(tmp_path, text)
    assert err.key == "devices[0].settings.birds"
    assert err.line == _line_of(text, "birds = 40")


def test_serial_device_needs_a_port(tmp_path):
    text = DEVICE.replace('port = "/dev/ttyUSB0"', 'baudrate = 9600') + AGENT
    err = _error(tmp_path, text)
    assert err.key == "devices[0].link.port" and err.line == _line_of(text, "[devices.link]")


def test_unknown_serial_link_key(tmp_path):
    text = DEVICE.replace('port = "/dev/ttyUSB0"', 'port = "/dev/ttyUSB0"\nspeed = 1') + AGENT
    err = _error(tmp_path, text)
    assert err.key == "devices[0].link.speed" and err.line == _line_of(text, "speed = 1")


def test_duplicate_device_names(tmp_path):
    text = DEVICE + DEVICE + AGENT
    err = _error(tmp_path, text)
    assert err.key == "devices[1].name" and "second device" in err.message


def test_unknown_action_kind_lists_the_known_ones(tmp_path):
    text = DEVICE + AGENT + '[[agents.actions]]\nkind = "dance"\n'
    err = _error(tmp_path, text)
    assert err.key == "agents[0].actions[1].kind" and err.line == _line_of(text, "dance")
    assert "breathing" in err.message and "live-mocap" in err.message


def test_an_action_naming_a_missing_device(tmp_path):
    text = DEVICE + AGENT.replace('devices = ["flock"]', 'devices = ["fastrak"]')
    err = _error(tmp_path, text)
    assert err.key == "agents[0].actions[0].params.devices"
    assert err.line == _line_of(text, 'devices = ["fastrak"]')
    assert "fastrak" in err.message and "flock" in err.message


def test_bad_action_params_come_from_the_actions_own_validation(tmp_path):
    text = DEVICE + AGENT + """
        [[agents.actions]]
        kind = "breathing"
        name = "breath"
        [agents.actions.params]
        rate = 10.0
        """
    err = _error(tmp_path, text)
    assert err.key == "agents[0].actions[1].params.rate"
    assert err.line == _line_of(text, "rate = 10.0")
    assert "<= 2.0" in err.message


def test_unknown_action_param(tmp_path):
    text = DEVICE + AGENT.replace('devices = ["flock"]', 'devices = ["flock"]\nwobble = 1')
    err = _error(tmp_path, text)
    assert err.key == "agents[0].actions[0].params.wobble"


def test_bad_mode_for_the_action(tmp_path):
    text = DEVICE + AGENT + '[[agents.actions]]\nkind = "breathing"\nmode = "sideways"\n'
    err = _error(tmp_path, text)
    assert err.key == "agents[0].actions[1].mode" and err.line == _line_of(text, "sideways")


def test_bad_skeleton(tmp_path):
    text = DEVICE + AGENT.replace('name = "alice"', 'name = "alice"\n[agents.skeleton]\n'
                                                    'type = "humanoid"\nheight = 7.0')
    err = _error(tmp_path, text)
    assert err.key == "agents[0].skeleton.height" and err.line == _line_of(text, "height")


def test_bad_agent_name(tmp_path):
    text = DEVICE + AGENT.replace('name = "alice"', 'name = "alice.b"')
    err = _error(tmp_path, text)
    assert err.key == "agents[0].name" and "not a valid name" in err.message


@pytest.mark.parametrize("endpoint", ["tcp://*:7700", "tcp://0.0.0.0:7700",
                                      "tcp://192.168.1.20:7700", "tcp://mocap-host:7700"])
def test_off_loopback_bind_without_keys_is_refused(tmp_path, endpoint):
    text = f'[daemon]\ncontrol = "{endpoint}"\n' + DEVICE + AGENT
    err = _error(tmp_path, text)
    assert err.key == "daemon.control" and err.line == _line_of(text, "control =")
    assert "CURVE" in err.message and "mocapd keys" in err.message


def test_off_loopback_bind_with_keys_is_accepted(tmp_path):
    make_keys(tmp_path / "keys")
    text = f'[daemon]\npublish = "tcp://*:7701"\ncurve_keys = "{tmp_path / "keys"}"\n'
    cfg = load_config(_write(tmp_path, text + DEVICE + AGENT))
    assert cfg.daemon.publish == "tcp://*:7701" and cfg.daemon.curve_keys == tmp_path / "keys"


def test_a_key_folder_without_keys_is_refused(tmp_path):
    (tmp_path / "nokeys").mkdir()
    text = f'[daemon]\ncurve_keys = "{tmp_path / "nokeys"}"\n' + DEVICE + AGENT
    err = _error(tmp_path, text)
    assert err.key == "daemon.curve_keys"


@pytest.mark.parametrize("which", ["folder", "authorized", "client_key"])
def test_key_files_anyone_may_write_are_refused_before_start(tmp_path, which, capsys):
    """`run --check` refuses what the daemon's start would refuse: a key folder, its
    authorised-clients folder or an authorised key that anyone may write."""
    paths = make_keys(tmp_path / "keys")
    target = {"folder": paths.directory, "authorized": paths.authorized_dir,
              "client_key": paths.authorized_dir / "client.key"}[which]
    target.chmod(0o777 if target.is_dir() else 0o666)
    text = f'[daemon]\ncurve_keys = "{paths.directory}"\n' + DEVICE + AGENT
    err = _error(tmp_path, text)
    assert err.key == "daemon.curve_keys" and err.line == _line_of(text, "curve_keys =")
    assert "writable by everyone" in err.message and "chmod" in err.message
    from mocapd.cli.main import main

    assert main(["run", "-c", str(tmp_path / "rig.toml"), "--check"]) == 2
    assert "writable by everyone" in capsys.readouterr().err
    target.chmod(0o700 if target.is_dir() else 0o600)
    load_config(_write(tmp_path, text))  # fixed by its owner: accepted


def test_bad_endpoint_syntax(tmp_path):
    err = _error(tmp_path, '[daemon]\ncontrol = "127.0.0.1:7700"\n' + DEVICE + AGENT)
    assert err.key == "daemon.control" and "endpoint" in err.message


def test_same_endpoint_twice(tmp_path):
    text = '[daemon]\ncontrol = "tcp://127.0.0.1:7700"\npublish = "tcp://127.0.0.1:7700"\n'
    err = _error(tmp_path, text + DEVICE + AGENT)
    assert err.key == "daemon.publish"


def test_an_empty_config_is_refused():
    with pytest.raises(TomlError, match="nothing to run"):
        parse_config("[daemon]\nrate = 30.0\n")


def test_the_error_text_names_file_line_and_key(tmp_path):
    text = DEVICE.replace('model = "flock"', 'model = "flok"')
    path = _write(tmp_path, text)
    with pytest.raises(TomlError) as info:
        load_config(path)
    assert str(info.value).startswith(f"{path}:{_line_of(text, 'flok')}: devices[0].model:")


def test_configured_starts_that_conflict_are_refused(tmp_path):
    text = DEVICE + AGENT + """
        [[agents.actions]]
        kind = "nod"
        name = "nod1"
        start = true
        [[agents.actions]]
        kind = "nod"
        name = "nod2"
        start = true
        """
    err = _error(tmp_path, text)
    assert err.key == "agents[0].actions[2].start" and "nod1" in err.message
    ok = text.replace('name = "nod2"\n        start = true',
                      'name = "nod2"\n        start = true\n        priority = 3')
    assert [a.priority for a in load_config(_write(tmp_path, ok)).agent("alice").actions] == [
        0, 0, 3]


def test_an_object_agent(tmp_path):
    text = """
        [[agents]]
        name = "crate"
        [agents.skeleton]
        type = "object"
        object = "box"
        [[agents.actions]]
        kind = "spin"
        start = true
        """
    cfg = load_config(_write(tmp_path, text))
    skeleton = cfg.agent("crate").skeleton
    assert skeleton.type == "object" and skeleton.build().name == "box"
    err = _error(tmp_path, text.replace('"box"', '"no-such-object"'))
    assert err.key == "agents[0].skeleton" and "no-such-object" in err.message
