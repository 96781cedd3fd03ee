"""Driver of a CAN bus of Xsens MTi sensors (entry point ``xsens-can``), orientation only.

An MTi configured for CAN output (SetCanOutputConfig, done once with Xsens' tools) starts
transmitting at power-up; there is no host command to start or stop it on the bus. The
handshake therefore listens: within ``handshake_timeout`` every configured sensor must
deliver a complete sample, otherwise the sensors that stayed silent are named in the
error (``DeviceError`` if none of them answered). Shutdown sends nothing to the sensors;
closing the link closes the adapter's channel (``C`` on an SLCAN adapter).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from mocapd.drivers.device_driver import DeviceDriver, DeviceError
from mocapd.drivers.frame import SensorFrame
from mocapd.drivers.settings import DriverSettings, setting
from mocapd.drivers.transports.protocols import MessageLink
from mocapd.drivers.xsens.codec import (
    ID_MAPS,
    QUAT_SCALES,
    XsensCanDecoder,
    XsensCanLayout,
)
from mocapd.faults import FaultCounter


def _int_auto(text: str) -> int:
    return int(text, 0)


def _channel(value: Any) -> str | int:
    if isinstance(value, bool) or not isinstance(value, str | int):
        raise ValueError(f"must be a channel name or number; got {value!r}")
    return value


@dataclass(frozen=True)
class XsensCanSettings(DriverSettings):
    """The settings of an Xsens MTi bus (config keys; CLI options use dashes)."""

    driver_model: ClassVar[str] = "xsens-can"

    sensors: int = setting(12, "MTi nodes on the bus", minimum=1, maximum=64)
    base_id: int = setting(0x100, "CAN id block of sensor 0", minimum=0, cli_type=_int_auto)
    id_stride: int = setting(0x20, "ids between two sensors' blocks", minimum=0,
                             cli_type=_int_auto)
    id_map: str = setting("compact", "message offsets in a block: compact (0..0x0C) or "
                          "xsens (the factory data identifiers)", choices=tuple(sorted(ID_MAPS)))
    extended_ids: bool | None = setting(None, "29-bit ids (default: when the ids do not fit "
                                        "11 bits)")
    quat_scale: str = setting("dbc", "quaternion divisor: dbc = 2^-15 or 32767",
                              choices=tuple(sorted(QUAT_SCALES)))
    rate: float = setting(100.0, "MTi output rate", minimum=1.0, maximum=400.0, unit="Hz")
    group_window: float | None = setting(None, "time a bus frame waits for missing sensors "
                                         "(default 1.5 / rate)", minimum=0.0,
                                         exclusive_minimum=True, unit="s")
    require_filter_valid: bool = setting(True, "invalidate orientations whose filter status "
                                         "is not valid")
    max_angular_speed: float = setting(0.0, "reject turns faster than this (0: off)",
                                       minimum=0.0, unit="rad/s")
    handshake_timeout: float = setting(2.0, "time every sensor has to deliver a sample in "
                                       "the handshake", minimum=0.0, exclusive_minimum=True,
                                       unit="s")
    require_all_sensors: bool = setting(False, "fail the handshake when a sensor is silent")
    can_interface: str = setting("slcan", "python-can interface")
    channel: str | int | None = setting(None, "CAN channel (slcan: tty path)",
                                        convert=_channel)
    bitrate: int = setting(1_000_000, "CAN bit rate", minimum=1, unit="bit/s")

    def checked(self) -> XsensCanSettings:
        try:
            self.layout()
        except ValueError as exc:
            text = str(exc)
            key = ("id_stride" if "id_stride" in text else
                   "extended_ids" if "11 bits" in text else "base_id")
            raise self.error(key, text) from None
        return self

    def layout(self) -> XsensCanLayout:
        """Which CAN id carries which message of which sensor."""
        return XsensCanLayout(sensors=self.sensors, base_id=self.base_id,
                              id_stride=self.id_stride, id_map=self.id_map,
                              extended=self.extended_ids)


class XsensCanDriver(DeviceDriver):
    """N Xsens MTi on one CAN bus -> one orientation frame per sample time."""

    model: ClassVar[str] = "xsens-can"
    transport_kind: ClassVar[str] = "can"
    has_position: ClassVar[bool] = False

    settings_type: ClassVar[type[XsensCanSettings]] = XsensCanSettings
    settings_title: ClassVar[str] = "Xsens MTi on CAN"

    def __init__(self, name: str, settings: Mapping[str, Any]) -> None:
        self.config = XsensCanSettings.from_mapping(settings)
        super().__init__(name, self.config.as_dict())
        self.handshake_timeout = self.config.handshake_timeout
        self.require_all = self.config.require_all_sensors
        self.decoder = self._fresh_decoder()
        #: sensors that delivered a sample during the last handshake.
        self.present = np.zeros(self.decoder.sensor_count, dtype=bool)

    @property
    def sensor_count(self) -> int:
        return self.decoder.sensor_count

    def link_settings(self) -> dict[str, Any]:
        """The ``CanLink`` settings these driver settings name (interface, channel, rate)."""
        return self.link_settings_from(self.settings)

    @staticmethod
    def link_settings_from(settings: Mapping[str, Any]) -> dict[str, Any]:
        """The ``CanLink`` settings that driver settings name."""
        cfg = XsensCanSettings.from_mapping(settings)
        return {"interface": cfg.can_interface, "channel": cfg.channel,
                "bitrate": cfg.bitrate}

    # -- life cycle -----------------------------------------------------------------------

    def initialise(self, link: MessageLink) -> None:
        decoder = self._fresh_decoder()
        present = np.zeros(decoder.sensor_count, dtype=bool)
        deadline = time.monotonic() + self.handshake_timeout
        while not present.all():
            left = deadline - time.monotonic()
            if left <= 0:
                break
            msg = link.recv(min(left, 0.1))
            if msg is None:
                frames = decoder.poll(time.monotonic_ns())
            else:
                frames = decoder.feed(msg, link.received_ns or time.monotonic_ns())
            for frame in frames:
                present |= frame.valid | (frame.extras["sample_time_us"] >= 0)
        self.present = present
        if not present.any():
            raise DeviceError(
                f"{self.name}: no MTi sample on the bus within {self.handshake_timeout:g} s "
                f"(ids from {decoder.layout.base_id:#x}, stride {decoder.layout.id_stride:#x})")
        if not present.all():
            silent = np.flatnonzero(~present).tolist()
            self.faults.count("sensor_absent", f"sensors {silent} silent in the handshake",
                              n=len(silent))
            if self.require_all:
                raise DeviceError(f"{self.name}: sensors {silent} did not answer")

    def start_streaming(self, link: MessageLink) -> None:
        # The MTi streams by itself; start from a clean assembly state.
        self.decoder = self._fresh_decoder()

    def read_frames(self, link: MessageLink, timeout: float) -> list[SensorFrame]:
        deadline = time.monotonic() + timeout
        frames: list[SensorFrame] = []
        while not frames:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            msg = link.recv(left)
            if msg is None:
                frames += self.decoder.poll(time.monotonic_ns())
                break
            frames += self.decoder.feed(msg, link.received_ns or time.monotonic_ns())
        return frames

    def shutdown(self, link: MessageLink) -> None:
        # Nothing to tell the sensors: they keep transmitting until powered off.
        return None

    def _fresh_decoder(self) -> XsensCanDecoder:
        return self._decoder_of(self.name, self.config, self.faults)

    @classmethod
    def decoder_for(cls, name: str, settings: Mapping[str, Any]) -> XsensCanDecoder:
        """A decoder with ``feed(msg, received_ns)`` (live bus or ``can.LogReader``)."""
        return cls._decoder_of(name, XsensCanSettings.from_mapping(settings), None)

    @staticmethod
    def _decoder_of(name: str, cfg: XsensCanSettings,
                    faults: FaultCounter | None) -> XsensCanDecoder:
        return XsensCanDecoder(name, cfg.layout(), quat_scale=cfg.quat_scale,
                               rate_hz=cfg.rate, group_window_s=cfg.group_window,
                               require_filter_valid=cfg.require_filter_valid,
                               max_angular_speed=cfg.max_angular_speed, faults=faults)
