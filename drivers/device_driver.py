"""The plugin interface of a device model (entry-point group ``mocapd.drivers``).

A driver knows one device model: its handshake, its stream commands and its decoder.
It does no threading and owns no port: ``mocapd.drivers.device.Device`` opens the
link, runs the reader thread, the watchdog and the reconnects, and calls the driver.

Links are the transports of ``mocapd.drivers.transports``:

- serial (``SerialLink``): ``read(size, timeout) -> bytes``, ``write(data)``,
  ``reset_input_buffer()``, ``set_rts(level) -> bool`` (False where the port has no
  modem lines, as a pty), ``close()``; ``received_ns`` of the last read.
- CAN (``CanLink``): ``recv(timeout) -> can.Message | None``, ``send(msg)``, ``close()``.
- HID (``HidLink``): ``read(size, timeout_ms) -> bytes``, ``write(data)``,
  ``send_feature_report(data)``, ``get_feature_report(report_id, size)``, ``close()``.

Every driver's frames pass its plausibility stage (``mocapd.drivers.plausibility``,
docs/plausibility.md) on their way out: ``read_frames`` of every subclass is wrapped
once, when the class is made, so that what it returns is checked (rejected readings
counted as ``implausible`` faults and marked invalid) whatever the driver does inside.
``checked_decoder`` gives an offline decoder with the same stage.
"""

from __future__ import annotations

import argparse
import functools
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from typing import Any, ClassVar

from mocapd.drivers.decoder import Decoder
from mocapd.drivers.frame import SensorFrame
from mocapd.drivers.plausibility import CheckedDecoder, PlausibilityFilter, PlausibilityLimits
from mocapd.drivers.settings import DriverSettings, SettingError
from mocapd.drivers.transports.protocols import Link
from mocapd.faults import FaultCounter


class DeviceError(Exception):
    """The device did not answer as its manual says (handshake failed, wrong reply)."""


class DeviceDriver(ABC):
    """One device model. Subclasses are registered as ``mocapd.drivers`` entry points."""

    #: entry-point name, also the ``--device`` value of the CLI (``"flock"``).
    model: ClassVar[str]
    #: ``"serial"``, ``"can"`` or ``"hid"``: which link ``Device`` opens for it.
    transport_kind: ClassVar[str]
    #: whether frames carry positions (False for orientation-only sensors).
    has_position: ClassVar[bool] = True
    #: the model's settings, declared once (``mocapd.drivers.settings``): the config's
    #: validation and the CLI options come from it. None: the model has no settings or
    #: (a plugin) writes ``add_arguments`` / ``settings_from_args`` itself.
    settings_type: ClassVar[type[DriverSettings] | None] = None
    #: the title of the model's CLI option group (default: the model name).
    settings_title: ClassVar[str] = ""

    def __init__(self, name: str, settings: Mapping[str, Any]) -> None:
        self.name = name
        self.settings = dict(settings)
        self.faults = FaultCounter(name)
        #: the plausibility stage of this driver's frames (module doc)
        self.plausibility = PlausibilityFilter(self.plausibility_limits(settings),
                                               self.faults, name)
        self._checking = 0

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        own = cls.__dict__.get("read_frames")
        if own is not None and not getattr(own, "_plausibility_checked", False):
            cls.read_frames = _checked_read(own)  # type: ignore[method-assign]

    def check_plausibility(self) -> None:
        """``SettingError`` if a per-sensor plausibility limit does not have one value per
        sensor of this driver (the config calls it once the driver is made)."""
        try:
            self.plausibility.check_sensors(self.sensor_count)
        except ValueError as exc:
            key, _, message = str(exc).partition(": ")
            model = getattr(self, "model", type(self).__name__)
            raise SettingError(model, key, message) from None

    @classmethod
    def plausibility_limits(cls, settings: Mapping[str, Any]) -> PlausibilityLimits:
        """The plausibility limits ``settings`` give (their ``plausib*`` keys, checked by
        the declared settings: ``SettingError`` names a bad one)."""
        keys = {f.name for f in DriverSettings.fields()}
        given = {k: v for k, v in settings.items() if str(k).replace("-", "_") in keys}
        checked: dict[str, Any] = {}
        fields = {f.name: f for f in DriverSettings.fields()}
        model = cls.settings_type.driver_model if cls.settings_type else \
            getattr(cls, "model", cls.__name__)
        for key, value in given.items():
            name = str(key).replace("-", "_")
            try:
                checked[name] = fields[name].check(model, value)
            except SettingError as exc:
                raise SettingError(model, str(key), exc.message) from None
        return PlausibilityLimits.from_settings(checked)

    @property
    @abstractmethod
    def sensor_count(self) -> int:
        """How many sensors each frame carries."""

    @abstractmethod
    def initialise(self, link: Link) -> None:
        """The device's real handshake (reset, configure, verify); raise DeviceError."""

    @abstractmethod
    def start_streaming(self, link: Link) -> None:
        """Put the device in stream mode."""

    @abstractmethod
    def read_frames(self, link: Link, timeout: float) -> list[SensorFrame]:
        """Read what the link has (waiting at most ``timeout`` s) and decode it.

        Returns the complete frames decoded from it (maybe none). Bad input is counted in
        ``self.faults`` and never becomes a frame.
        """

    def stream_reader(self, link: Link) -> Callable[[], list[SensorFrame]]:
        """A callable that does what ``read_frames(link, 0)`` does (what the link has,
        decoded, through the plausibility stage), for a stream host that calls it each
        time the port is readable. A driver may return one with fewer calls per read; it
        must then only read what is there (timeout 0): the host gives it the link under
        its own stop check (``HostedStream``)."""
        return functools.partial(self.read_frames, link, 0.0)

    def bytes_to_frame(self) -> int:
        """The fewest bytes a byte stream must still deliver before the next
        ``read_frames`` can complete a frame; 1 (the default) when the driver does not
        know. A stream host (the daemon loop) asks the port to report readable only once
        that many bytes are in, so a frame that trickles in over several milliseconds
        costs one read rather than one per chunk."""
        return 1

    @abstractmethod
    def shutdown(self, link: Link) -> None:
        """Stop streaming and put the device to rest the way its manual says."""

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """Add this model's settings as CLI options (``--birds 12 --ert``...): one per
        field of ``settings_type``."""
        if cls.settings_type is not None:
            cls.settings_type.add_arguments(parser, cls.settings_title or cls.model)

    @classmethod
    def settings_from_args(cls, args: argparse.Namespace) -> dict[str, Any]:
        """The settings mapping (as in the config file) from parsed CLI options."""
        if cls.settings_type is None:
            return {}
        return cls.settings_type.settings_from_args(args)

    @classmethod
    def checked_decoder(cls, name: str, settings: Mapping[str, Any]) -> Decoder:
        """``decoder_for``, its frames through the plausibility stage of ``settings``
        (what the live path publishes; its rejections count in the decoder's faults)."""
        decoder = cls.decoder_for(name, settings)
        stage = PlausibilityFilter(cls.plausibility_limits(settings), decoder.faults, name)
        return CheckedDecoder(decoder, stage)  # type: ignore[return-value]

    @classmethod
    def decoder_for(cls, name: str, settings: Mapping[str, Any]) -> Decoder:
        """A fresh stream decoder for offline decoding (``mocapd decode``).

        ``feed(chunk, received_ns)`` takes bytes (serial), one report (HID) or one
        ``can.Message`` (CAN); see ``mocapd.drivers.decoder``.
        """
        raise NotImplementedError(f"{cls.__name__} has no offline decoder")


def _checked_read(read: Callable[..., list[SensorFrame]]) -> Callable[..., list[SensorFrame]]:
    """``read_frames`` whose frames pass the driver's plausibility stage once (an
    override calling ``super().read_frames`` is checked at the outermost call only)."""

    @functools.wraps(read)
    def read_frames(self: DeviceDriver, link: Link, timeout: float) -> list[SensorFrame]:
        # getattr(self, name, default) without its call (a subclass may not have run
        # DeviceDriver.__init__)
        try:
            depth = self._checking
        except AttributeError:
            depth = 0
        self._checking = depth + 1
        try:
            frames = read(self, link, timeout)
        finally:
            self._checking = depth
        if depth or not frames:
            return frames
        try:
            stage = self.plausibility
        except AttributeError:
            return frames
        if stage is not None:
            stage.apply(frames)
        return frames

    read_frames._plausibility_checked = True  # type: ignore[attr-defined]
    return read_frames
