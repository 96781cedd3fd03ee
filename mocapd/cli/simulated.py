"""Simulated devices for ``mocapd run``: a ``[[devices]]`` entry with ``simulate`` runs on
an in-process simulator instead of hardware.

One mechanism for every family: the device's ``simulate`` table holds options of
``mocapd sim MODEL`` (``motion = "warm_up"``, ``loop = true``, ``ert = true``...; a key
is the option's name with underscores or dashes), read by that command's own parser and
built by its own code (``mocapd.cli.sim.build_simulator``); an option the table does not
give takes the value of the device's setting or link key of the same name (a flock's
``birds`` and ``ert``, a Polhemus' ``stations``, an Xsens bus's ``sensors`` and ids), so
the simulator serves what the driver expects. Once started, the simulator is connected
to the device through its link: a serial device's ``port`` becomes the simulator's pty,
a CAN device's link the simulated SLCAN adapter's pty (``interface = "slcan"``), and a
HID device gets the simulator's HID double as its ``hid_module``. The daemon sees a
device like any other; it never imports a simulator.

Errors in the table are located (file, line, key) like every other config error.
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from mocapd.tomlsource import TomlDocument, TomlError

log = logging.getLogger(__name__)

#: ``mocapd sim`` options that make no sense inside the daemon.
_NOT_HERE = {"print_config": "the daemon is the config's user",
             "link": "the daemon connects the device to the simulator itself",
             "duration": "the simulator serves as long as the daemon runs"}
#: Options naming a file, read relative to the config file's folder.
_PATH_DESTS = ("placement", "motion", "replay")


@dataclass
class SimulatedDevice:
    """A started simulator and the device it serves."""

    device: str
    model: str
    sim: Any
    #: where the device was connected (for the start line)
    connection: str
    warnings: list[str]


class SimulatedDevices:
    """The simulators of a config's simulated devices (``start`` them before the daemon's
    devices open their links, ``stop`` them after the daemon stopped)."""

    def __init__(self) -> None:
        self.started: list[SimulatedDevice] = []

    def stop(self) -> None:
        """Stop every simulator started (in reverse order). Idempotent."""
        while self.started:
            entry = self.started.pop()
            try:
                entry.sim.stop()
            except Exception:  # a simulator's stop failing must not hide the daemon's exit
                log.exception("simulated device %s: stopping its simulator failed",
                              entry.device)

    def __enter__(self) -> SimulatedDevices:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start_simulated(config: Any) -> SimulatedDevices:
    """Start a simulator for each device of ``config`` (a ``mocapd.daemon.config.Config``)
    marked ``simulate`` and point its link at it (``config.devices`` is updated).

    Raises ``TomlError`` (located in the config file) for a bad ``simulate`` table, and
    ``OSError`` when a simulator cannot start; nothing stays running then."""
    devices = SimulatedDevices()
    doc: TomlDocument | None = None
    try:
        for index, device in enumerate(config.devices):
            if device.simulate is None:
                continue
            if doc is None:
                doc = _document(config.source)
            device_config, entry = _start_one(doc, index, device, config.source)
            config.devices[index] = device_config
            devices.started.append(entry)
    except BaseException:
        devices.stop()
        raise
    return devices


def _document(source: str | None) -> TomlDocument:
    if source is None or not Path(source).is_file():
        return TomlDocument("", source or "<config>")  # errors unlocated, still named
    return TomlDocument.load(source)


def _start_one(doc: TomlDocument, index: int, device: Any, source: str | None
               ) -> tuple[Any, SimulatedDevice]:
    from mocapd.cli import sim as sim_command
    from mocapd.drivers import registry

    where = ("devices", index, "simulate")
    parser = sim_command.model_parser(device.model)
    if parser is None:
        known = ", ".join(sorted(registry.simulator_classes())) or "none"
        raise doc.error(where, f"no simulator of model {device.model!r} is registered "
                               f"(simulators: {known})")
    args = parser.parse_args([])
    base = Path(source).resolve().parent if source else Path.cwd()
    actions = {a.dest: a for a in parser._actions if a.dest != "help"}
    given: set[str] = set()
    for key, value in device.simulate.items():
        dest = key.replace("-", "_")
        if dest in _NOT_HERE:
            raise doc.error((*where, key), f"not an option of a simulated device: "
                                           f"{_NOT_HERE[dest]}")
        action = actions.get(dest)
        if action is None or dest.startswith("_"):
            options = ", ".join(sorted(d for d in actions if d not in _NOT_HERE
                                       and not d.startswith("_")))
            raise doc.error((*where, key), f"not an option of the {device.model} simulator "
                                           f"(mocapd sim {device.model} --help; known: "
                                           f"{options})")
        if dest in _PATH_DESTS and isinstance(value, str):
            value = _relative_file(value, base)
        setattr(args, dest, _option_value(doc, (*where, key), action, value))
        given.add(dest)
    _follow_device(doc, index, device, actions, args, given)
    try:
        built = sim_command.build_simulator(device.model, args)
    except sim_command.SimSetupError as exc:
        raise doc.error(where, str(exc)) from None
    kind = registry.get_driver(device.model).transport_kind
    built.sim.start()
    try:
        link, connection = _connect(kind, dict(device.link), built.sim, device.model)
        if built.faults is not None:
            built.faults.schedule()
    except BaseException:
        built.sim.stop()
        raise
    warnings = sim_command.performer_warnings(device.model, args, built)
    entry = SimulatedDevice(device.name, device.model, built.sim, connection, warnings)
    return replace(device, link=link), entry


def _relative_file(value: str, base: Path) -> str:
    """``value`` as a path next to the config file when such a file exists there (a
    shipped placement name or ``warm_up`` stays as written)."""
    path = Path(value).expanduser()
    if not path.is_absolute() and (base / path).exists():
        return str(base / path)
    return str(path) if path.is_absolute() else value


def _option_value(doc: TomlDocument, where: tuple[Any, ...], action: argparse.Action,
                  value: Any) -> Any:
    """A TOML value as argparse would have stored it for this option (its type, choices
    and flag kind checked), or a located error."""
    flag = f"--{action.dest.replace('_', '-')}"
    if isinstance(action, argparse._StoreTrueAction | argparse._StoreFalseAction):
        if not isinstance(value, bool):
            raise doc.error(where, f"must be true or false ({flag} is a flag), not {value!r}")
        return value if isinstance(action, argparse._StoreTrueAction) else not value
    if isinstance(action, argparse._AppendAction):
        values = value if isinstance(value, list) else [value]
        return [_scalar(doc, where, action, v, flag) for v in values]
    return _scalar(doc, where, action, value, flag)


def _scalar(doc: TomlDocument, where: tuple[Any, ...], action: argparse.Action, value: Any,
            flag: str) -> Any:
    if isinstance(value, bool | list | dict):
        raise doc.error(where, f"must be a single value for {flag}, not {value!r}")
    text = value if isinstance(value, str) else str(value)
    try:
        converted = action.type(text) if callable(action.type) else text
    except (ValueError, TypeError, argparse.ArgumentTypeError) as exc:
        raise doc.error(where, f"bad value {value!r} for {flag}: {exc}") from None
    if action.choices is not None and converted not in action.choices:
        choices = ", ".join(str(c) for c in action.choices)
        raise doc.error(where, f"must be one of {choices} (for {flag}); got {value!r}")
    return converted


def _follow_device(doc: TomlDocument, index: int, device: Any,
                   actions: dict[str, argparse.Action], args: argparse.Namespace,
                   given: set[str]) -> None:
    """Options the table does not give take the device's setting or link key of the same
    name (the simulator's own options only, not the performer's or the faults')."""
    from mocapd.cli.sim import _COMMON_DESTS

    for part, values in (("settings", device.settings), ("link", device.link)):
        for key, value in values.items():
            if key in given or key in _COMMON_DESTS or key not in actions or value is None:
                continue
            try:
                setattr(args, key, _option_value(doc, ("devices", index, part, key),
                                                 actions[key], value))
            except TomlError:
                continue  # a setting the simulator spells differently: its default holds
            given.add(key)


def _connect(kind: str, link: dict[str, Any], sim: Any, model: str
             ) -> tuple[dict[str, Any], str]:
    """The device's link pointed at the started simulator, and where that is."""
    from mocapd.cli.sim import _served_path

    if kind == "hid":
        hid = getattr(sim, "hid", None)
        if hid is None:
            raise OSError(f"the {model} simulator has no HID double to connect to")
        if "path" in link:
            link["path"] = getattr(sim, "data_path", link["path"])
        return {**link, "hid_module": hid}, "an in-process HID double"
    path = _served_path(sim)
    if path is None:
        raise OSError(f"the {model} simulator serves no port a {kind} device can open")
    if kind == "serial":
        return {**link, "port": path}, path
    if kind == "can":
        link = {**link, "interface": "slcan", "channel": path}
        link.setdefault("sleep_after_open", 0)  # the simulated adapter is ready at once
        return link, f"slcan {path}"
    raise OSError(f"a simulated {kind} device is not supported (serial, can, hid)")


__all__ = ["SimulatedDevice", "SimulatedDevices", "start_simulated"]
