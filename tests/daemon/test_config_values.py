"""Bad values in a daemon config are refused before anything starts: NaN and infinities
wherever a number goes, ports outside 1..65535, absurd line rates, two devices on one
serial port, ``[devices]`` written as a table, nesting tomllib cannot parse. Each error
names the file, the line and the key, and ``mocapd run --check`` / ``mocapd run`` exit 2.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from mocapd.cli.main import main
from mocapd.daemon.config import load_config
from mocapd.tomlsource import TomlError, finite_number, number_problem, port_problem

DEVICE = """
[[devices]]
name = "flock"
model = "flock"
{device}
[devices.link]
port = "/dev/ttyUSB0"
{link}
[devices.settings]
birds = 12
{settings}
"""

AGENT = """
[[agents]]
name = "alice"
[[agents.actions]]
kind = "live-mocap"
name = "live"
{action}
[agents.actions.params]
devices = ["flock"]
"""


def _rig(daemon: str = "", device: str = "", link: str = "", settings: str = "",
         action: str = "") -> str:
    head = f"[daemon]\n{daemon}\n" if daemon else ""
    return head + DEVICE.format(device=device, link=link, settings=settings) \
        + AGENT.format(action=action)


def _line_of(text: str, needle: str) -> int:
    for number, line in enumerate(text.splitlines(), 1):
        if needle in line:
            return number
    raise AssertionError(needle)


def _check(tmp_path: Path, capsys, text: str) -> str:
    """``mocapd run --check`` on ``text``: asserts exit 2, returns the error line."""
    path = tmp_path / "rig.toml"
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    code = main(["run", "--config", str(path), "--check"])
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert err.startswith("mocapd") and "error: " in err, err
    assert "\n" not in err and "Traceback" not in err
    return err


def _located(err: str, tmp_path: Path, text: str, needle: str, key: str) -> None:
    where = f"{tmp_path / 'rig.toml'}:{_line_of(textwrap.dedent(text), needle)}:"
    assert where in err, err
    assert f" {key}: " in err, err


NAN_CASES = [
    # (section keyword argument, line written, the key the error names)
    ("daemon", "rate = nan", "daemon.rate"),
    ("daemon", "rate = inf", "daemon.rate"),
    ("daemon", "status_interval = nan", "daemon.status_interval"),
    ("daemon", "calibration_window = -inf", "daemon.calibration_window"),
    ("device", "watchdog = nan", "devices[0].watchdog"),
    ("device", "backoff = [0.5, nan]", "devices[0].backoff[1]"),
    ("action", "weight = nan", "agents[0].actions[0].weight"),
    ("action", "duration = nan", "agents[0].actions[0].duration"),
    ("settings", "rate = nan", "devices[0].settings.rate"),
    ("settings", "max_speed = inf", "devices[0].settings.max_speed"),
    ("link", "write_timeout = nan", "devices[0].link.write_timeout"),
]


@pytest.mark.parametrize(("where", "line", "key"), NAN_CASES)
def test_nan_and_infinity_are_refused_wherever_a_number_goes(tmp_path, capsys, where, line,
                                                            key):
    text = _rig(**{where: line})
    err = _check(tmp_path, capsys, text)
    _located(err, tmp_path, text, line, key)
    assert "finite" in err


def test_an_inline_table_nan_is_located_at_its_line(tmp_path, capsys):
    text = _rig() + '[agents.skeleton]\ntype = "humanoid"\nheight = nan\n'
    err = _check(tmp_path, capsys, text)
    _located(err, tmp_path, text, "height = nan", "agents[0].skeleton.height")


@pytest.mark.parametrize(("line", "key", "needle"), [
    ('rate = 0.5', "daemon.rate", ">= 1"),
    ('status_interval = 1e9', "daemon.status_interval", "<= 3600"),
    ('calibration_window = 0', "daemon.calibration_window", ">= 0.05"),
])
def test_numbers_out_of_range_name_their_key(tmp_path, capsys, line, key, needle):
    text = _rig(daemon=line)
    err = _check(tmp_path, capsys, text)
    _located(err, tmp_path, text, line, key)
    assert needle in err


@pytest.mark.parametrize(("endpoint", "needle"), [
    ("tcp://127.0.0.1:70000", "port 70000 is out of range (1..65535"),
    ("tcp://127.0.0.1:65536", "port 65536 is out of range"),
    ("tcp://127.0.0.1:-5", "is not a number"),
    ("tcp://127.0.0.1:77x", "is not a number"),
    ("tcp://::1:7700", "IPv6 address goes in brackets"),
])
def test_control_and_publish_ports_outside_1_to_65535_are_refused(tmp_path, capsys, endpoint,
                                                                   needle):
    for key in ("control", "publish"):
        line = f'{key} = "{endpoint}"'
        text = _rig(daemon=line)
        err = _check(tmp_path, capsys, text)
        _located(err, tmp_path, text, line, f"daemon.{key}")
        assert needle in err


def test_an_ipv6_loopback_endpoint_is_accepted(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text(_rig(daemon='control = "tcp://[::1]:7700"\npublish = "tcp://[::1]:*"'),
                    encoding="utf-8")
    assert load_config(path).daemon.control == "tcp://[::1]:7700"


def test_a_port_override_on_the_command_line_is_checked_too(tmp_path, capsys):
    path = tmp_path / "rig.toml"
    path.write_text(_rig(), encoding="utf-8")
    assert main(["run", "--config", str(path), "--check",
                 "--control", "tcp://127.0.0.1:65536"]) == 2
    assert "--control" in capsys.readouterr().err


@pytest.mark.parametrize(("line", "key"), [
    ("baudrate = -1", "devices[0].link.baudrate"),
    ("baudrate = 0", "devices[0].link.baudrate"),
    ("baudrate = 99999999999", "devices[0].link.baudrate"),
    ("bytesize = 9", "devices[0].link.bytesize"),
])
def test_negative_or_absurd_baud_rates_are_refused(tmp_path, capsys, line, key):
    text = _rig(link=line)
    err = _check(tmp_path, capsys, text)
    _located(err, tmp_path, text, line, key)
    if "baudrate" in line:
        assert "50..4000000 baud" in err


def test_the_drivers_own_rate_list_is_kept(tmp_path, capsys):
    text = _rig(settings="baudrate = 12345")
    err = _check(tmp_path, capsys, text)
    _located(err, tmp_path, text, "baudrate = 12345", "devices[0].settings.baudrate")


def test_two_devices_on_one_serial_port_are_refused(tmp_path, capsys):
    second = DEVICE.format(device="", link="", settings="").replace(
        'name = "flock"', 'name = "other"').replace("/dev/ttyUSB0", "/dev/../dev/ttyUSB0")
    text = _rig() + second
    err = _check(tmp_path, capsys, text)
    lines = textwrap.dedent(text).splitlines()
    second_port = [n for n, line in enumerate(lines, 1) if line.startswith("port =")][1]
    assert f"rig.toml:{second_port}: devices[1].link.port: " in err
    assert "already the port of device 'flock'" in err


def test_devices_written_as_a_table_gets_the_hint(tmp_path, capsys):
    text = '[devices]\nname = "flock"\nmodel = "flock"\n[devices.link]\nport = "/dev/x"\n'
    err = _check(tmp_path, capsys, text)
    assert "rig.toml:1: devices: " in err
    assert "write [[devices]] for each entry, not [devices]" in err


def test_actions_written_as_a_table_gets_the_hint(tmp_path, capsys):
    text = _rig().replace("[[agents.actions]]", "[agents.actions]")
    err = _check(tmp_path, capsys, text)
    _located(err, tmp_path, text, "[agents.actions]", "agents[0].actions")
    assert "[[agents.actions]]" in err


def test_a_3000_deep_inline_array_is_a_located_error_not_a_traceback(tmp_path, capsys):
    text = _rig() + "[agents.skeleton]\n" + 'type = "humanoid"\n' \
        + "height = " + "[" * 3000 + "]" * 3000 + "\n"
    err = _check(tmp_path, capsys, text)
    assert f"rig.toml:{_line_of(text, 'height = [[')}:" in err
    assert "nested more than" in err


def test_nesting_just_under_the_limit_still_reaches_the_key_check(tmp_path, capsys):
    text = _rig() + "[agents.skeleton]\n" + "height = " + "[" * 60 + "]" * 60 + "\n"
    err = _check(tmp_path, capsys, text)
    _located(err, tmp_path, text, "height = [[", "agents[0].skeleton.height")


def test_short_waits_in_a_device_section_chooses_the_drivers_preset(tmp_path):
    from mocapd.drivers.flock.driver import SHORT_WAITS

    path = tmp_path / "rig.toml"
    path.write_text(_rig(device="short_waits = true", settings="point_wait_s = 0.2"),
                    encoding="utf-8")
    device = load_config(path).devices[0]
    assert device.short_waits
    assert device.settings["point_wait_s"] == 0.2  # written in the file: wins
    for key, value in SHORT_WAITS.items():
        if key != "point_wait_s":
            assert device.settings[key] == value
    path.write_text(_rig(), encoding="utf-8")
    assert load_config(path).devices[0].settings == {"birds": 12}


def test_short_waits_for_a_driver_without_a_preset_is_refused(tmp_path, capsys):
    text = ('[[devices]]\nname = "tracker"\nmodel = "fastrak"\nshort_waits = true\n'
            '[devices.link]\nport = "/dev/ttyS0"\n')
    err = _check(tmp_path, capsys, text)
    _located(err, tmp_path, text, "short_waits", "devices[0].short_waits")
    assert "no short handshake waits" in err


def test_run_without_check_exits_2_too(tmp_path):
    """The whole command in a process of its own: ``mocapd run`` refuses as --check does,
    before binding anything."""
    path = tmp_path / "rig.toml"
    path.write_text(_rig(daemon="rate = nan"), encoding="utf-8")
    result = subprocess.run([sys.executable, "-m", "mocapd", "run", "--config", str(path)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    assert "daemon.rate: must be finite" in result.stderr
    assert "Traceback" not in result.stderr


def test_the_value_vocabulary():
    assert number_problem(float("nan"), 0, 1) and number_problem(float("inf"))
    assert number_problem(True) and number_problem("1")
    assert number_problem(2, 0, 1) == "must be <= 1; got 2"
    assert finite_number(3, 1, 5) == 3.0
    with pytest.raises(ValueError, match="finite"):
        finite_number(float("nan"), 0.0, 1.0)
    assert port_problem("7700") == "" and port_problem(65535) == ""
    assert port_problem("65536") and port_problem(0) and port_problem("x") \
        and port_problem(True)


def test_every_load_error_is_a_toml_error(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text("x = " + "{a = " * 200 + "1" + "}" * 200 + "\n", encoding="utf-8")
    with pytest.raises(TomlError, match=r"rig.toml:1: .*nested"):
        load_config(path)


@pytest.mark.parametrize(("option", "endpoint", "needle"), [
    ("--control", "tcp://0.0.0.0:7799", "loopback endpoints only (tcp://127.0.0.1:PORT); "
                                        "got tcp://0.0.0.0:7799"),
    ("--publish", "tcp://127.0.0.1:99999", "port 99999 is out of range"),
])
def test_demo_refuses_a_bad_endpoint_up_front_with_its_port(capsys, option, endpoint, needle):
    assert main(["demo", option, endpoint, "--seconds", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert f"{option}: " in err and needle in err and "\n" not in err


def test_port_0_and_star_both_mean_a_free_port():
    from mocapd.daemon.config import endpoint_problem

    for port in ("0", "*"):
        assert endpoint_problem(f"tcp://127.0.0.1:{port}", None) == ""
