"""Plugin discovery: usable classes, reported failures, clear errors for unknown models."""

from __future__ import annotations

from importlib.metadata import EntryPoint

import pytest

from mocapd.drivers import registry
from mocapd.drivers.device_driver import DeviceDriver
from mocapd.drivers.registry import UnknownModelError


class GoodDriver(DeviceDriver):
    model = "good"
    transport_kind = "serial"

    @property
    def sensor_count(self) -> int:
        return 1

    def initialise(self, link):
        pass

    def start_streaming(self, link):
        pass

    def read_frames(self, link, timeout):
        return []

    def shutdown(self, link):
        pass


class MisnamedDriver(GoodDriver):
    model = "other"


class NotADriver:
    model = "plain"


class GoodSimulator:
    @classmethod
    def add_arguments(cls, parser):
        pass

    @classmethod
    def from_args(cls, args):
        return cls()


class HalfSimulator:
    @classmethod
    def add_arguments(cls, parser):
        pass


def _ep(name: str, value: str, group: str) -> EntryPoint:
    return EntryPoint(name=name, value=value, group=group)


@pytest.fixture
def plugins(monkeypatch):
    here = __name__
    eps = {
        registry.DRIVER_GROUP: [
            _ep("good", f"{here}:GoodDriver", registry.DRIVER_GROUP),
            _ep("missing", "mocapd.drivers.no_such_model.driver:Driver", registry.DRIVER_GROUP),
            _ep("plain", f"{here}:NotADriver", registry.DRIVER_GROUP),
            _ep("misnamed", f"{here}:MisnamedDriver", registry.DRIVER_GROUP),
        ],
        registry.SIMULATOR_GROUP: [
            _ep("good", f"{here}:GoodSimulator", registry.SIMULATOR_GROUP),
            _ep("half", f"{here}:HalfSimulator", registry.SIMULATOR_GROUP),
        ],
    }
    monkeypatch.setattr(registry, "entry_points", lambda group: eps.get(group, []))
    registry.refresh()
    yield eps
    monkeypatch.undo()
    registry.refresh()


def test_usable_drivers_and_reported_failures(plugins):
    assert registry.driver_classes() == {"good": GoodDriver}
    unavailable = registry.unavailable_drivers()
    assert set(unavailable) == {"missing", "plain", "misnamed"}
    assert "No module named" in unavailable["missing"]
    assert "not a DeviceDriver subclass" in unavailable["plain"]
    assert "registered as 'misnamed'" in unavailable["misnamed"]
    assert registry.registered_models() == ["good", "misnamed", "missing", "plain"]


def test_get_driver(plugins):
    assert registry.get_driver("good") is GoodDriver
    with pytest.raises(UnknownModelError) as err:
        registry.get_driver("fob")
    text = str(err.value)
    assert "'fob'" in text and "known: good" in text and "missing" in text
    with pytest.raises(UnknownModelError, match=r"registered but unavailable.*No module"):
        registry.get_driver("missing")


def test_simulators(plugins):
    assert registry.simulator_classes() == {"good": GoodSimulator}
    assert "lacks from_args" in registry.unavailable_simulators()["half"]
    assert registry.get_simulator("good") is GoodSimulator
    with pytest.raises(UnknownModelError, match="known: good"):
        registry.get_simulator("nope")


def test_installed_models_never_crash_discovery():
    models = set(registry.registered_models())
    assert {"flock", "fastrak", "liberty", "xsens-can", "hydra"} <= models
    usable = registry.driver_classes()
    unavailable = registry.unavailable_drivers()
    assert set(usable) | set(unavailable) == models
    for cls in usable.values():
        assert issubclass(cls, DeviceDriver)
        assert cls.transport_kind in ("serial", "can", "hid")


class FastOptions(GoodDriver):
    model = "fast"

    @classmethod
    def add_arguments(cls, parser):
        g = parser.add_argument_group("fast")
        g.add_argument("--max-speed", type=float, default=5.0)
        g.add_argument("--stations", type=int, default=4)
        g.add_argument("--format", choices=("binary", "ascii"), default="binary")

    @classmethod
    def settings_from_args(cls, args):
        return {"max_speed": args.max_speed, "stations": args.stations, "format": args.format}


class SlowOptions(GoodDriver):
    model = "slow"

    @classmethod
    def add_arguments(cls, parser):
        parser.add_argument("--max-speed", type=float, default=20.0)
        parser.add_argument("--birds", type=int, required=True)
        parser.add_argument("--ert", action="store_true")
        parser.add_argument("--format", choices=("pos-quat", "matrix"), default="pos-quat")

    @classmethod
    def settings_from_args(cls, args):
        return {"max_speed": args.max_speed, "birds": args.birds, "ert": args.ert,
                "format": args.format}


def _merged():
    import argparse

    parser = argparse.ArgumentParser()
    parser.add_argument("--device")
    options = registry.ModelOptions(parser, {"fast": FastOptions, "slow": SlowOptions})
    return parser, options


def test_model_options_keep_each_models_defaults():
    parser, options = _merged()
    args = parser.parse_args(["--device", "fast"])
    assert options.settings("fast", args) == {"max_speed": 5.0, "stations": 4,
                                              "format": "binary"}
    args = parser.parse_args(["--device", "slow", "--birds", "3"])
    assert options.settings("slow", args) == {"max_speed": 20.0, "birds": 3, "ert": False,
                                              "format": "pos-quat"}
    args = parser.parse_args(["--device", "slow", "--birds", "3", "--max-speed", "2", "--ert",
                              "--format", "matrix"])
    assert options.settings("slow", args) == {"max_speed": 2.0, "birds": 3, "ert": True,
                                              "format": "matrix"}
    assert options.given("slow", args) == {"birds", "max_speed", "ert", "format"}


def test_a_shared_flag_takes_each_models_choices_and_types():
    parser, options = _merged()
    args = parser.parse_args(["--device", "fast", "--format", "ascii"])
    assert options.settings("fast", args)["format"] == "ascii"
    args = parser.parse_args(["--device", "fast", "--format", "matrix"])
    with pytest.raises(registry.ModelOptionError, match="invalid choice: 'matrix'"):
        options.settings("fast", args)
    args = parser.parse_args(["--device", "fast", "--stations", "four"])
    with pytest.raises(registry.ModelOptionError, match="invalid int value"):
        options.settings("fast", args)


def test_a_model_flag_equal_to_a_command_option_is_read_from_it():
    import argparse

    class Baud(GoodDriver):
        model = "baud"

        @classmethod
        def add_arguments(cls, parser):
            parser.add_argument("--baudrate", type=int, choices=(9600, 115200), default=9600)

        @classmethod
        def settings_from_args(cls, args):
            return {"baudrate": args.baudrate}

    parser = argparse.ArgumentParser()
    parser.add_argument("--baudrate", type=int, default=argparse.SUPPRESS)
    options = registry.ModelOptions(parser, {"baud": Baud})
    assert options.settings("baud", parser.parse_args([])) == {"baudrate": 9600}
    assert options.settings("baud", parser.parse_args(["--baudrate", "115200"])) == {
        "baudrate": 115200}
    with pytest.raises(registry.ModelOptionError, match="invalid choice"):
        options.settings("baud", parser.parse_args(["--baudrate", "38400"]))


def test_model_options_refuse_another_models_flag_and_enforce_required():
    parser, options = _merged()
    args = parser.parse_args(["--device", "fast", "--ert"])
    with pytest.raises(registry.ModelOptionError, match="--ert does not apply to --device fast"):
        options.settings("fast", args)
    args = parser.parse_args(["--device", "slow"])
    with pytest.raises(registry.ModelOptionError, match="required: --birds"):
        options.settings("slow", args)


def test_model_options_survive_a_broken_plugin():
    import argparse

    class Broken(GoodDriver):
        model = "broken"

        @classmethod
        def add_arguments(cls, parser):
            raise RuntimeError("bug")

    parser = argparse.ArgumentParser()
    options = registry.ModelOptions(parser, {"broken": Broken, "fast": FastOptions})
    assert "add_arguments failed" in options.problems["broken"]
    assert options.settings("fast", parser.parse_args([]))["stations"] == 4


def test_entry_points_are_read_once_per_process(monkeypatch):
    reads = []
    real = registry.entry_points

    def counting(group):
        reads.append(group)
        return real(group=group)

    monkeypatch.setattr(registry, "entry_points", counting)
    registry.refresh()
    try:
        for _ in range(3):
            registry.get_driver("flock")
            registry.driver_classes()
            registry.registered_models()
        assert reads == [registry.DRIVER_GROUP]
        registry.refresh()
        registry.registered_models()
        assert reads == [registry.DRIVER_GROUP] * 2
    finally:
        monkeypatch.undo()
        registry.refresh()
