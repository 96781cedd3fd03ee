"""Device models and simulators found through entry points (``mocapd.drivers``,
``mocapd.simulators``): a new device is a plugin, registered without editing core files.

A plugin that fails to import (not written yet, a missing optional dependency, a bug) is
reported in ``unavailable_drivers()`` / ``unavailable_simulators()`` with the reason and
never breaks the others. Entry points are read once per process; ``refresh()`` reads
them again.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Mapping
from importlib.metadata import EntryPoint, entry_points
from typing import Any, NoReturn

from mocapd.drivers.device_driver import DeviceDriver
from mocapd.entry_groups import forget, group_entry_points

log = logging.getLogger(__name__)

DRIVER_GROUP = "mocapd.drivers"
SIMULATOR_GROUP = "mocapd.simulators"

_SIMULATOR_METHODS = ("add_arguments", "from_args")


class UnknownModelError(LookupError):
    """No usable plugin of that name; the message lists the known and unavailable ones."""


_loaded: dict[tuple[str, str], tuple[Any, str | None]] = {}


def _entry_points(group: str) -> dict[str, EntryPoint]:
    """The group's entry points, read once per process (see :func:`refresh`)."""
    return group_entry_points(group, entry_points)


def refresh() -> None:
    """Read the entry points again: for a plugin installed while the process runs."""
    forget(DRIVER_GROUP)
    forget(SIMULATOR_GROUP)
    _loaded.clear()


def _load(ep: EntryPoint, group: str) -> tuple[Any, str | None]:
    """(object, None) or (None, reason), remembered per entry point."""
    key = (group, ep.name)
    if key not in _loaded:
        _loaded[key] = _load_now(ep, group)
    return _loaded[key]


def _load_now(ep: EntryPoint, group: str) -> tuple[Any, str | None]:
    try:
        obj = ep.load()
    except Exception as exc:  # any import-time failure of a plugin is reported, not raised
        reason = f"cannot import {ep.value}: {type(exc).__name__}: {exc}"
        log.debug("%s plugin %s unavailable: %s", group, ep.name, reason)
        return None, reason
    if group == DRIVER_GROUP:
        if not (isinstance(obj, type) and issubclass(obj, DeviceDriver)):
            return None, f"{ep.value} is not a DeviceDriver subclass"
        model = getattr(obj, "model", None)
        if model != ep.name:
            return None, f"{ep.value}.model is {model!r}, registered as {ep.name!r}"
    elif group == SIMULATOR_GROUP:
        missing = [m for m in _SIMULATOR_METHODS if not callable(getattr(obj, m, None))]
        if missing:
            return None, f"{ep.value} lacks {', '.join(missing)}"
    return obj, None


def _scan(group: str) -> tuple[dict[str, Any], dict[str, str]]:
    usable: dict[str, Any] = {}
    unavailable: dict[str, str] = {}
    for name, ep in sorted(_entry_points(group).items()):
        obj, reason = _load(ep, group)
        if reason is None:
            usable[name] = obj
        else:
            unavailable[name] = reason
    return usable, unavailable


def driver_classes() -> dict[str, type[DeviceDriver]]:
    """Every importable driver class by model name (``"flock"`` -> ``FlockDriver``)."""
    return _scan(DRIVER_GROUP)[0]


def unavailable_drivers() -> dict[str, str]:
    """Registered driver models that cannot be used, with the reason."""
    return _scan(DRIVER_GROUP)[1]


def simulator_classes() -> dict[str, Any]:
    """Every importable simulator class by model name."""
    return _scan(SIMULATOR_GROUP)[0]


def unavailable_simulators() -> dict[str, str]:
    """Registered simulators that cannot be used, with the reason."""
    return _scan(SIMULATOR_GROUP)[1]


def registered_models(group: str = DRIVER_GROUP) -> list[str]:
    """Names registered in ``group``, usable or not (for CLI choices and help)."""
    return sorted(_entry_points(group))


def get_driver(model: str) -> type[DeviceDriver]:
    """The driver class of ``model``; ``UnknownModelError`` lists the choices."""
    return _get(DRIVER_GROUP, model, "device model")


def get_simulator(model: str) -> Any:
    """The simulator class of ``model``; ``UnknownModelError`` lists the choices."""
    return _get(SIMULATOR_GROUP, model, "simulator")


def _get(group: str, model: str, what: str) -> Any:
    eps = _entry_points(group)
    ep = eps.get(model)
    if ep is not None:
        obj, reason = _load(ep, group)
        if reason is None:
            return obj
        raise UnknownModelError(f"{what} {model!r} is registered but unavailable: {reason}")
    usable, unavailable = _scan(group)
    known = ", ".join(sorted(usable)) or "none"
    text = f"unknown {what} {model!r}; known: {known}"
    if unavailable:
        text += "; unavailable: " + ", ".join(sorted(unavailable))
    raise UnknownModelError(text)


# -- CLI options of several models in one parser ------------------------------------------


class ModelOptionError(ValueError):
    """An option was given that the chosen model does not have, or the model's own
    parser rejects the value (bad type or choice, missing required option)."""


class _OwnParser(argparse.ArgumentParser):
    """A model's own options parser: errors become ``ModelOptionError``."""

    def error(self, message: str) -> NoReturn:
        raise ModelOptionError(f"{self.prog}: {message}")


class _ActionLog:
    """Stands in for an ``argparse`` parser or group while a plugin's ``add_arguments``
    runs: forwards every call to the real one and keeps the actions it made."""

    def __init__(self, real: Any, actions: list[argparse.Action]) -> None:
        self._real = real
        self.actions = actions

    def add_argument(self, *args: Any, **kwargs: Any) -> argparse.Action:
        action = self._real.add_argument(*args, **kwargs)
        self.actions.append(action)
        return action

    def add_argument_group(self, *args: Any, **kwargs: Any) -> _ActionLog:
        return _ActionLog(self._real.add_argument_group(*args, **kwargs), self.actions)

    def add_mutually_exclusive_group(self, *args: Any, **kwargs: Any) -> _ActionLog:
        return _ActionLog(self._real.add_mutually_exclusive_group(*args, **kwargs),
                          self.actions)

    def set_defaults(self, **kwargs: Any) -> None:
        self._real.set_defaults(**kwargs)


_TOKENS = "_model_option_tokens"


class _Collect(argparse.Action):
    """In the merged parser: keeps the option string and its raw values, in order, for
    the chosen model's own parser to interpret."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: Any, option_string: str | None = None) -> None:
        tokens = list(getattr(namespace, _TOKENS, []))
        if values is None:
            raw: list[str] = []
        elif isinstance(values, list):
            raw = [str(v) for v in values]
        else:
            raw = [str(values)]
        tokens.append((option_string or self.option_strings[0], raw))
        setattr(namespace, _TOKENS, tokens)


class ModelOptions:
    """The options of several plugin classes (``add_arguments`` / ``settings_from_args``)
    in one parser, as ``mocapd decode --device flock --birds 12 --format pos-quat``.

    The merged parser only collects what was typed; the chosen model's own parser (with
    its types, choices, defaults and required options) then reads it, so a flag that two
    models share with different meanings (``--format`` of a FASTRAK and of a Flock)
    works for each, and an option of another model is refused. A model flag equal to an
    option of the command itself (``--baudrate`` of ``mocapd record``) is read from that
    option.
    """

    def __init__(self, parser: argparse.ArgumentParser, classes: Mapping[str, Any]) -> None:
        self._classes = dict(classes)
        self._own: dict[str, _OwnParser] = {}
        self._flags: dict[str, dict[str, argparse.Action]] = {}
        self._borrowed: dict[str, list[argparse.Action]] = {}
        self.problems: dict[str, str] = {}
        merged_flags: set[str] = set()
        for model, cls in sorted(self._classes.items()):
            own = _OwnParser(prog=f"--device {model}", add_help=False)
            actions: list[argparse.Action] = []
            try:
                cls.add_arguments(_ActionLog(own, actions))
            except Exception as exc:  # a plugin bug must not break the whole CLI
                self.problems[model] = f"add_arguments failed: {exc!r}"
                continue
            self._own[model] = own
            group = parser.add_argument_group(f"{model} options (--device {model})")
            flags: dict[str, argparse.Action] = {}
            borrowed: list[argparse.Action] = []
            shared: list[str] = []
            for action in actions:
                if not action.option_strings:
                    continue  # a positional cannot be merged
                flags.update({f: action for f in action.option_strings})
                if _add_collector(group, action):
                    merged_flags.update(action.option_strings)
                    continue
                shared.append(_usage(action))
                if not set(action.option_strings) & merged_flags:
                    borrowed.append(action)  # the command has this option itself
            if shared:
                # argparse shows a flag once; say here what this model makes of it.
                group.description = "also, as this model reads them: " + "; ".join(shared)
            self._flags[model] = flags
            self._borrowed[model] = borrowed

    def namespace(self, model: str, args: argparse.Namespace) -> argparse.Namespace:
        """The options of ``model`` as its own parser reads what the user typed."""
        own = self._own.get(model)
        if own is None:
            raise ModelOptionError(self.problems.get(model, f"no options for {model!r}"))
        argv: list[str] = []
        for flag, raw in getattr(args, _TOKENS, []):
            if flag not in self._flags[model]:
                raise ModelOptionError(f"option {flag} does not apply to --device {model}")
            argv += [flag, *raw]
        for action in self._borrowed[model]:
            value = getattr(args, action.dest, None)
            if value is not None and action.nargs is None:
                argv += [action.option_strings[0], str(value)]
        return own.parse_args(argv)

    def settings(self, model: str, args: argparse.Namespace) -> dict[str, Any]:
        """``settings_from_args`` of ``model`` over ``namespace(model, args)``."""
        return dict(self._classes[model].settings_from_args(self.namespace(model, args)))

    def given(self, model: str, args: argparse.Namespace) -> set[str]:
        """The option dests of ``model`` the user typed."""
        flags = self._flags.get(model, {})
        return {flags[f].dest for f, _ in getattr(args, _TOKENS, []) if f in flags}


def _metavar(action: argparse.Action) -> str | None:
    if action.metavar is not None:
        return str(action.metavar)
    if action.choices is not None:
        return "{" + ",".join(str(c) for c in action.choices) + "}"
    return None if action.nargs == 0 else action.dest.upper()


def _usage(action: argparse.Action) -> str:
    """``--format {pos-quat,matrix} (default pos-quat)`` for a help line."""
    text = "/".join(action.option_strings)
    metavar = _metavar(action)
    if metavar:
        text += f" {metavar}"
    if action.default not in (None, False, argparse.SUPPRESS):
        text += f" (default {action.default})"
    return text


def _add_collector(group: Any, action: argparse.Action) -> bool:
    metavar = _metavar(action)
    kwargs: dict[str, Any] = dict(action=_Collect, nargs=action.nargs, dest=_TOKENS,
                                  default=argparse.SUPPRESS, help=action.help)
    if action.nargs != 0:
        kwargs["metavar"] = metavar
    try:
        group.add_argument(*action.option_strings, **kwargs)
    except argparse.ArgumentError:
        return False  # another model (or the command) has this flag already
    return True
