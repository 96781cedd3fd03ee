"""Device settings declared once per driver.

A driver's settings are a frozen dataclass derived from ``DriverSettings`` whose fields
are made with ``setting(default, help, ...)``: name, type (the annotation), default,
choices or range, unit and help. From that one declaration come

- the settings object: ``Settings.from_mapping(mapping)`` checks every key and value and
  returns the validated, typed object the driver reads (``cfg.stations``);
- the configuration's validation: a bad value raises ``SettingError`` naming its key, so
  the config loader can point at the file line (``devices[0].settings.hemisphere: must
  be one of forward, aft, ...; got 'up'``);
- the command-line options: ``add_arguments`` adds ``--<name-with-dashes>`` per field
  with the same default, and ``settings_from_args`` reads them back into a mapping.

Supported field types: ``int``, ``float``, ``str``, ``bool``, each optionally ``| None``
(None: "not set", often "decided from the other settings"), and any other type through a
``convert`` function (an item list given as ``"2,11,0"`` or ``[2, 11, 0]``).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Self

import numpy as np

from mocapd.drivers import plausibility as _p

_SPEC = "mocapd.setting"

#: units as the help says them ("in" alone reads like cut-off text)
_UNIT_WORDS = {"in": "inches", "s": "seconds", "deg": "degrees"}
_TYPE_NAMES = {str: "a string", int: "an integer", float: "a number", bool: "true or false"}


class SettingError(ValueError):
    """A device setting is wrong; ``key`` names it (None: the settings as a whole)."""

    def __init__(self, model: str, key: str | None, message: str) -> None:
        self.driver_model = model
        self.key = key
        self.message = message
        super().__init__(f"{model}: {key}: {message}" if key else f"{model}: {message}")


@dataclass(frozen=True, slots=True)
class Spec:
    """What ``setting`` records about a field besides its name, type and default."""

    help: str
    choices: tuple[Any, ...] | None = None
    minimum: float | None = None
    maximum: float | None = None
    #: for a number: whether ``minimum`` itself is refused (``> 0`` rather than ``>= 0``)
    exclusive_minimum: bool = False
    unit: str = ""
    #: turns a given value (text from the CLI, a TOML value) into the field's value;
    #: raises ValueError or TypeError with a message naming what is wrong
    convert: Callable[[Any], Any] | None = None
    #: how the CLI reads the option's text (default: the field's type, or str with convert)
    cli_type: Callable[[str], Any] | None = None


def setting(default: Any, help: str, *, choices: tuple[Any, ...] | None = None,
            minimum: float | None = None, maximum: float | None = None,
            exclusive_minimum: bool = False, unit: str = "",
            convert: Callable[[Any], Any] | None = None,
            cli_type: Callable[[str], Any] | None = None) -> Any:
    """A settings field: ``stations: int = setting(4, "active receivers", minimum=1)``."""
    spec = Spec(help=help, choices=choices, minimum=minimum, maximum=maximum,
                exclusive_minimum=exclusive_minimum, unit=unit, convert=convert,
                cli_type=cli_type)
    return dataclasses.field(default=default, metadata={_SPEC: spec})


@dataclass(frozen=True, slots=True)
class Field:
    """One declared setting, as the validation and the CLI see it."""

    name: str
    #: the annotation's type (``int`` for ``int | None``; ``object`` for a union of types)
    type: type
    default: Any
    spec: Spec

    @property
    def flag(self) -> str:
        """The command-line option: ``--max-speed`` for ``max_speed``."""
        return "--" + self.name.replace("_", "-")

    def check(self, model: str, value: Any) -> Any:
        """``value`` as the field holds it; ``SettingError`` naming the field if wrong."""
        spec = self.spec
        if value is None:
            return self.default
        if spec.convert is not None:
            try:
                value = spec.convert(value)
            except (ValueError, TypeError) as exc:
                raise SettingError(model, self.name, str(exc)) from None
        else:
            value = self._typed(model, value)
        if isinstance(value, float) and value != value:
            raise SettingError(model, self.name, "must be a number, not NaN")
        if spec.choices is not None and value not in spec.choices:
            raise SettingError(model, self.name, f"must be one of "
                               f"{', '.join(map(_choice, spec.choices))}; got {value!r}")
        if spec.minimum is not None:
            if spec.exclusive_minimum and not value > spec.minimum:
                raise SettingError(model, self.name, f"must be > {spec.minimum:g}; got {value!r}")
            elif value < spec.minimum:
                raise SettingError(model, self.name, f"must be >= {spec.minimum:g}; got {value!r}")
        if spec.maximum is not None and value > spec.maximum:
            raise SettingError(model, self.name, f"must be <= {spec.maximum:g}; got {value!r}")
        return value

    def _typed(self, model: str, value: Any) -> Any:
        kind = self.type
        is_bool = isinstance(value, bool)
        ok = isinstance(value, kind) and not (kind is int and is_bool)
        if kind is float and isinstance(value, int) and not is_bool:
            value, ok = float(value), True
        if not ok:
            raise SettingError(model, self.name, f"must be "
                               f"{_TYPE_NAMES.get(kind, kind.__name__)}, not "
                               f"{type(value).__name__} {value!r}")
        return value

    def describe_default(self) -> str:
        """The default as help text shows it (``2,11,0`` for a tuple, ``''`` if empty)."""
        if isinstance(self.default, float):
            return f"{self.default:g}"
        return show(self.default) or "''"


def show(value: Any) -> str:
    """A setting's value as typed on a command line."""
    if isinstance(value, tuple):
        return ",".join(":".join(map(str, v)) if isinstance(v, tuple) else str(v)
                        for v in value)
    return str(value)


def _choice(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


@dataclass(frozen=True)
class DriverSettings:
    """Base of a driver's settings dataclass (``@dataclass(frozen=True)`` subclasses).

    Subclasses declare their fields with ``setting`` and may override ``checked`` for
    what involves several fields. ``ignored_keys`` are keys that may sit beside the
    settings (a serial link's ``port`` in a capture header) and are dropped.

    Every driver inherits the fields of its plausibility stage
    (``mocapd.drivers.plausibility``, docs/plausibility.md): what a reading of a
    body-worn sensor may do between two frames.
    """

    #: the driver's entry-point name, for error messages
    driver_model: ClassVar[str] = ""
    ignored_keys: ClassVar[frozenset[str]] = frozenset()

    plausibility: bool = setting(True, "reject readings no body-worn sensor can produce "
                                 "(docs/plausibility.md)")
    plausible_speed: float | tuple[float, ...] = setting(
        _p.DEFAULT_SPEED, "fastest plausible sensor speed (one value, or one per sensor)",
        unit="m/s", convert=_p.limit_value)
    plausible_turn_rate: float | tuple[float, ...] = setting(
        _p.DEFAULT_TURN_RATE, "fastest plausible sensor turn (one value, or one per sensor)",
        unit="rad/s", convert=_p.limit_value)
    plausible_position_slack: float = setting(
        _p.DEFAULT_POSITION_SLACK, "noise allowance on a position jump", minimum=0.0,
        maximum=1.0, unit="m")
    plausible_turn_slack: float = setting(
        float(round(np.degrees(_p.DEFAULT_TURN_SLACK), 6)), "noise allowance on a turn",
        minimum=0.0, maximum=180.0, unit="deg")
    plausible_acceleration: float = setting(
        _p.DEFAULT_ACCELERATION, "fastest plausible change of a sensor's speed",
        minimum=0.0, exclusive_minimum=True, maximum=1e6, unit="m/s^2")
    plausible_angular_acceleration: float = setting(
        _p.DEFAULT_ANGULAR_ACCELERATION, "fastest plausible change of a sensor's turn rate",
        minimum=0.0, exclusive_minimum=True, maximum=1e7, unit="rad/s^2")
    plausible_confirm: int = setting(
        _p.DEFAULT_CONFIRM, "readings in a row, plausible among themselves, that accept a "
        "sensor's new pose", minimum=2, maximum=1000)
    plausible_gap: float = setting(
        _p.DEFAULT_GAP, "a sensor unseen this long takes its next reading as it is",
        minimum=0.0, exclusive_minimum=True, maximum=3600.0, unit="s")
    plausible_flip_check: bool = setting(
        True, "hold a reading that one flipped sign of a data word would bring back near "
        "the sensor's last pose, until readings confirm it")
    plausible_flip_turn: float = setting(
        float(round(np.degrees(_p.DEFAULT_FLIP_TURN), 6)), "turn beyond which the sign-flip "
        "test runs (plus twice the sensor's own recent turn)", minimum=0.0, maximum=180.0,
        unit="deg")
    plausible_flip_jump: float = setting(
        _p.DEFAULT_FLIP_JUMP, "position jump beyond which the sign-flip test runs",
        minimum=0.0, maximum=10.0, unit="m")

    @classmethod
    def fields(cls) -> tuple[Field, ...]:
        """The declared settings, in declaration order."""
        return _fields(cls)

    @classmethod
    def from_mapping(cls, settings: Mapping[str, Any]) -> Self:
        """The validated settings; ``SettingError`` names the first bad key.

        Keys may be written with dashes (``max-speed``); a None value means "not set".
        """
        known = {f.name: f for f in cls.fields()}
        values: dict[str, Any] = {}
        for key, value in settings.items():
            name = str(key).replace("-", "_")
            if name in cls.ignored_keys:
                continue
            field = known.get(name)
            if field is None:
                raise SettingError(cls.driver_model, str(key), f"unknown setting (known: "
                                   f"{', '.join(known)})")
            try:
                values[name] = field.check(cls.driver_model, value)
            except SettingError as exc:
                raise SettingError(cls.driver_model, str(key), exc.message) from None
        return cls(**values).checked()

    def checked(self) -> Self:
        """Checks across fields and derived values; returns the settings to use.

        Raise ``self.error(key, message)`` for a bad combination.
        """
        return self

    def error(self, key: str | None, message: str) -> SettingError:
        """A ``SettingError`` of this model."""
        return SettingError(self.driver_model, key, message)

    def as_dict(self) -> dict[str, Any]:
        """The settings as a mapping of config keys (what ``from_mapping`` reads back)."""
        return {f.name: getattr(self, f.name) for f in self.fields()}

    # -- the command line ---------------------------------------------------------------

    @classmethod
    def add_arguments(cls, parser: Any, title: str) -> None:
        """One option per setting, in a group called ``title``, defaults as declared."""
        group = parser.add_argument_group(title)
        for f in cls.fields():
            help_text = f.spec.help
            if f.spec.minimum is not None and f.spec.maximum is not None:
                help_text += f", {f.spec.minimum:g}..{f.spec.maximum:g}"
            if f.spec.unit:
                help_text += f", in {_UNIT_WORDS.get(f.spec.unit, f.spec.unit)}"
            if f.default is not None:
                help_text += f" (default {f.describe_default()})"
            help_text = help_text.replace("%", "%%")
            if f.type is bool and f.spec.convert is None:
                group.add_argument(f.flag, action=argparse.BooleanOptionalAction,
                                   default=f.default, help=help_text)
                continue
            kwargs: dict[str, Any] = {"default": f.default, "help": help_text}
            if f.spec.convert is not None:
                kwargs["type"] = f.spec.cli_type or str
            else:
                kwargs["type"] = f.spec.cli_type or (f.type if f.type in _TYPE_NAMES else str)
                if f.spec.choices is not None:
                    kwargs["choices"] = f.spec.choices
            if f.spec.unit and "choices" not in kwargs:
                kwargs["metavar"] = f.spec.unit.upper().replace(" ", "")
            group.add_argument(f.flag, **kwargs)

    @classmethod
    def settings_from_args(cls, args: argparse.Namespace) -> dict[str, Any]:
        """The settings mapping (config keys) from options parsed by ``add_arguments``;
        a setting left unset (None: decided from the others) is left out."""
        return {f.name: getattr(args, f.name) for f in cls.fields()
                if getattr(args, f.name, None) is not None}


@functools.cache
def _fields(cls: type) -> tuple[Field, ...]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        spec = f.metadata.get(_SPEC)
        if spec is None:
            raise TypeError(f"{cls.__name__}.{f.name} is not declared with setting()")
        out.append(Field(f.name, _base_type(hints[f.name]), f.default, spec))
    # The model's own settings first, the ones every driver inherits after them.
    inherited = {f.name for f in dataclasses.fields(DriverSettings)}
    return tuple(sorted(out, key=lambda f: f.name in inherited))


def _base_type(hint: Any) -> Any:
    """The type a value is checked against: ``int`` for ``int`` or ``int | None``, ``tuple``
    for ``tuple[int, ...]``, ``object`` for ``str | int`` (which needs a ``convert``)."""
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        hint = args[0] if len(args) == 1 else object
    return typing.get_origin(hint) or hint
