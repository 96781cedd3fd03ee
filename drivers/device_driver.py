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
"""

from __future__ import annotations

import argparse
from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import Any, ClassVar

from mocapd.drivers.decoder import Decoder
from mocapd.drivers.frame import SensorFrame
from mocapd.drivers.settings import DriverSettings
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
    def decoder_for(cls, name: str, settings: Mapping[str, Any]) -> Decoder:
        """A fresh stream decoder for offline decoding (``mocapd decode``).

        ``feed(chunk, received_ns)`` takes bytes (serial), one report (HID) or one
        ``can.Message`` (CAN); see ``mocapd.drivers.decoder``.
        """
        raise NotImplementedError(f"{cls.__name__} has no offline decoder")
