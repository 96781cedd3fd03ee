"""Each driver declares its settings once: the config file, the CLI and the driver agree."""

from __future__ import annotations

import argparse

import pytest

from mocapd.cli import decode
from mocapd.drivers import registry
from mocapd.drivers.fastrak.driver import FastrakSettings
from mocapd.drivers.liberty.driver import LibertySettings
from mocapd.drivers.polhemus_common import PolhemusSettings
from mocapd.drivers.settings import Field, SettingError, show

DRIVERS = {m: cls for m, cls in registry.driver_classes().items()
           if cls.settings_type is not None}


def _decode_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    decode.add_arguments(parser)
    return parser


#: settings a value needs beside it to be valid: (CLI words, config keys)
COMPANIONS = {("xsens-can", "id_map"): (["--id-stride", "0x100"], {"id_stride": 0x100})}


def _typed(field: Field) -> tuple[list[str], object]:
    """CLI words that set ``field`` to a valid value other than its default (when the
    type allows one), and that value as a config file would write it."""
    spec = field.spec
    if field.type is bool and spec.convert is None:
        flag = field.flag if not field.default else "--no-" + field.flag[2:]
        return [flag], not field.default
    if spec.choices is not None:
        value = next(c for c in spec.choices if c != field.default)
    elif spec.convert is not None:
        value = show(field.default) if field.default is not None else "x"
    elif field.type is str:
        value = (field.default or "") + "x"
    elif field.default is None:
        low = spec.minimum or 0
        value = field.type(low + 1 if spec.exclusive_minimum else low)
    elif field.default == 0:
        value = field.type(1)
    else:
        value = field.default * 2
        if spec.maximum is not None and value > spec.maximum:
            value = field.type(spec.minimum)
    return [field.flag, show(value) if isinstance(value, tuple) else str(value)], value


@pytest.mark.parametrize("model", sorted(DRIVERS))
def test_every_setting_is_a_cli_option_meaning_the_same_as_the_config_key(model):
    cls = DRIVERS[model]
    parser = _decode_parser()
    for field in cls.settings_type.fields():
        words, value = _typed(field)
        more_words, more = COMPANIONS.get((model, field.name), ([], {}))
        args = parser.parse_args(["--device", model, *words, *more_words, "f.mcr",
                                  "--jsonl", "-"])
        from_cli = cls.settings_type.from_mapping(args._model_options.settings(model, args))
        from_config = cls.settings_type.from_mapping({field.name: value, **more})
        assert from_cli == from_config, field.name
        if field.spec.convert is None:
            assert getattr(from_cli, field.name) != field.default, field.name


@pytest.mark.parametrize("model", sorted(DRIVERS))
def test_cli_and_config_defaults_agree(model):
    cls = DRIVERS[model]
    args = _decode_parser().parse_args(["--device", model, "f.mcr", "--jsonl", "-"])
    cli = cls.settings_type.from_mapping(args._model_options.settings(model, args))
    assert cli == cls.settings_type.from_mapping({})
    own = argparse.ArgumentParser()
    cls.add_arguments(own)
    defaults = vars(own.parse_args([]))
    for field in cls.settings_type.fields():
        assert defaults[field.name] == field.default, field.name


def test_the_polhemus_trackers_share_one_settings_base():
    shared = {f.name for f in PolhemusSettings.fields()}
    for cls in (FastrakSettings, LibertySettings):
        assert issubclass(cls, PolhemusSettings)
        assert shared <= {f.name for f in cls.fields()}
    # the link's keys beside the settings (a capture header's) are the link's business
    assert FastrakSettings.from_mapping({"port": "/dev/ttyS0", "baudrate": 9600}).stations == 4


def test_a_bad_setting_names_its_key_and_what_is_allowed():
    cls = DRIVERS["flock"].settings_type
    with pytest.raises(SettingError) as info:
        cls.from_mapping({"hemisphere": "up"})
    assert info.value.key == "hemisphere"
    assert info.value.message == ("must be one of forward, aft, upper, lower, left, right; "
                                  "got 'up'")
    with pytest.raises(SettingError, match=r"unknown setting .*known: birds, ert"):
        cls.from_mapping({"colour": "red"})
    with pytest.raises(SettingError, match="must be an integer, not str"):
        cls.from_mapping({"birds": "12"})
