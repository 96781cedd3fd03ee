"""A device's declared settings in a config file: a bad value is located at its line."""

from __future__ import annotations

import textwrap

import pytest

from mocapd.daemon.config import parse_config
from mocapd.tomlsource import TomlError

CONFIG = """
[[devices]]
name = "a"
model = "fastrak"
[devices.link]
port = "/dev/ttyS0"

[[devices]]
name = "b"
model = "liberty"
[devices.link]
port = "/dev/ttyS1"

[[devices]]
name = "c"
model = "flock"
[devices.link]
port = "/dev/ttyS2"
[devices.settings]
birds = 2
hemisphere = "up"
"""


def test_a_bad_value_in_a_config_file_is_located_at_its_line():
    with pytest.raises(TomlError) as info:
        parse_config(textwrap.dedent(CONFIG), "rig.toml")
    err = info.value
    assert err.key == "devices[2].settings.hemisphere"
    assert err.line == textwrap.dedent(CONFIG).splitlines().index('hemisphere = "up"') + 1
    assert str(err) == (f"rig.toml:{err.line}: devices[2].settings.hemisphere: must be one "
                        "of forward, aft, upper, lower, left, right; got 'up'")


def test_a_combination_error_is_located_at_the_key_it_names():
    text = textwrap.dedent(CONFIG).replace('hemisphere = "up"', "group = false")
    with pytest.raises(TomlError) as info:
        parse_config(text, "rig.toml")
    assert info.value.key == "devices[2].settings.group"
    assert "group mode" in info.value.message
