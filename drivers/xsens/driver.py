"""Driver of a CAN bus of Xsens MTi sensors (entry point ``xsens-can``), orientation only.

An MTi configured for CAN output (SetCanOutputConfig, done once with Xsens' tools) starts
transmitting at power-up; there is no host command to start or stop it on the bus. The
handshake therefore listens: within ``handshake_timeout`` every configured sensor must
deliver a complete sample, otherwise the sensors that stayed silent are named in the
error (``DeviceError`` if none of them answered). Shutdown sends nothing to the sensors;
closing the link closes the adapter's channel (``C`` on an SLCAN adapter).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np

from mocapd.drivers.device_driver import DeviceDriver, DeviceError
from mocapd.drivers.frame import SensorFrame
from mocapd.drivers.transports.protocols import MessageLink
from mocapd.drivers.xsens.codec import (
    ID_MAPS,
    QUAT_SCALES,
    XsensCanDecoder,
    decoder_from_settings,
)
from mocapd.faults import FaultCounter

#: Settings with their defaults (config keys; CLI options are the same with dashes).
DEFAULTS: dict[str, Any] = {
    "sensors": 12,
    "base_id": 0x100,
    "id_stride": 0x20,
    "id_map": "compact",
    "extended_ids": None,
    "quat_scale": "dbc",
    "rate": 100.0,
    "group_window": None,
    "require_filter_valid": True,
    "max_angular_speed": 0.0,
    "handshake_timeout": 2.0,
    "require_all_sensors": False,
    "can_interface": "slcan",
    "channel": None,
    "bitrate": 1_000_000,
}


def _int_auto(text: str) -> int:
    return int(text, 0)


class XsensCanDriver(DeviceDriver):
    """N Xsens MTi on one CAN bus -> one orientation frame per sample time."""

    model: ClassVar[str] = "xsens-can"
    transport_kind: ClassVar[str] = "can"
    has_position: ClassVar[bool] = False

    def __init__(self, name: str, settings: Mapping[str, Any]) -> None:
        merged = {**DEFAULTS, **{k: v for k, v in settings.items() if v is not None}}
        super().__init__(name, merged)
        self.handshake_timeout = float(merged["handshake_timeout"])
        if self.handshake_timeout <= 0:
            raise ValueError("handshake_timeout must be > 0")
        self.require_all = bool(merged["require_all_sensors"])
        self.decoder = self.decoder_for(name, merged, faults=self.faults)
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
        merged = {**DEFAULTS, **settings}
        out: dict[str, Any] = {"interface": merged["can_interface"],
                               "channel": merged["channel"], "bitrate": merged["bitrate"]}
        return out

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
        return self.decoder_for(self.name, self.settings, faults=self.faults)

    # -- settings -------------------------------------------------------------------------

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        g = parser.add_argument_group("Xsens MTi on CAN")
        g.add_argument("--sensors", type=int, default=12, help="MTi nodes on the bus (12)")
        g.add_argument("--base-id", type=_int_auto, default=0x100,
                       help="CAN id block of sensor 0 (0x100)")
        g.add_argument("--id-stride", type=_int_auto, default=0x20,
                       help="ids between two sensors' blocks (0x20)")
        g.add_argument("--id-map", choices=sorted(ID_MAPS), default="compact",
                       help="message offsets in a block: compact (0..0x0C) or xsens "
                            "(the factory data identifiers)")
        g.add_argument("--extended-ids", action=argparse.BooleanOptionalAction, default=None,
                       help="29-bit ids (default: when the ids do not fit 11 bits)")
        g.add_argument("--quat-scale", choices=sorted(QUAT_SCALES), default="dbc",
                       help="quaternion divisor: dbc = 2^-15 (default) or 32767")
        g.add_argument("--rate", type=float, default=100.0, help="MTi output rate, Hz")
        g.add_argument("--group-window", type=float, default=None,
                       help="seconds a bus frame waits for missing sensors (1.5/rate)")
        g.add_argument("--max-angular-speed", type=float, default=0.0,
                       help="reject turns faster than this, rad/s (0: off)")
        g.add_argument("--can-interface", default="slcan", help="python-can interface")
        g.add_argument("--channel", default=None, help="CAN channel (slcan: tty path)")
        g.add_argument("--bitrate", type=int, default=1_000_000, help="CAN bit rate")

    @classmethod
    def settings_from_args(cls, args: argparse.Namespace) -> dict[str, Any]:
        keys = ("sensors", "base_id", "id_stride", "id_map", "extended_ids", "quat_scale",
                "rate", "group_window", "max_angular_speed", "can_interface", "channel",
                "bitrate")
        return {k: getattr(args, k) for k in keys
                if hasattr(args, k) and getattr(args, k) is not None}

    @classmethod
    def decoder_for(cls, name: str, settings: Mapping[str, Any],
                    faults: FaultCounter | None = None) -> XsensCanDecoder:
        """A decoder with ``feed(msg, received_ns)`` (live bus or ``can.LogReader``)."""
        merged = {**DEFAULTS, **{k: v for k, v in settings.items() if v is not None}}
        decoder = decoder_from_settings(name, merged)
        if faults is not None:
            decoder.faults = faults
        return decoder
