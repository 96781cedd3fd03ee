"""Driver of the Razer Hydra over USB HID (entry point ``hydra``), as VRPN drives it.

Handshake (protocols.md 4.3): listen up to ``initial_wait`` s for a 52-byte report (the
base may already be in motion-controller mode); otherwise send the 91-byte feature report
0 that selects motion-controller mode, read feature report 0 back, and wait up to
``mode_switch_wait`` s for the first report. A report of any other size means the
device's mode was changed behind the driver's back: the driver raises ``DeviceError`` and
``Device`` closes and reopens the link (VRPN reconnects the same way). On shutdown a base
that was switched by the driver is put back in gamepad mode.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Mapping
from typing import Any, ClassVar

from mocapd.drivers.device_driver import DeviceDriver, DeviceError
from mocapd.drivers.frame import SensorFrame
from mocapd.drivers.hydra.codec import FRAMES, REPORT_SIZE, HydraDecoder, decoder_from_settings
from mocapd.drivers.transports.protocols import ReportLink
from mocapd.faults import FaultCounter

log = logging.getLogger(__name__)

VENDOR_ID = 0x1532
PRODUCT_ID = 0x0300
FEATURE_REPORT_LEN = 91

#: Non-zero bytes of the mode commands (index: value); byte 0 is the report id 0.
MOTION_MODE = {6: 0x01, 8: 0x04, 9: 0x03, 89: 0x06}
GAMEPAD_MODE = {6: 0x01, 8: 0x04, 9: 0x00, 89: 0x05}

#: Read size: a report larger than 52 bytes must show up as such, not be truncated.
READ_SIZE = 64

DEFAULTS: dict[str, Any] = {
    "path": None,
    "vid": VENDOR_ID,
    "pid": PRODUCT_ID,
    "frame": "device",
    "hemisphere_tracking": True,
    "max_speed": 20.0,
    "rate": 250.0,
    "initial_wait": 1.0,
    "mode_switch_wait": 5.0,
    "restore_gamepad": True,
}


def mode_command(values: Mapping[int, int]) -> bytes:
    """The 91-byte feature report for a mode (report id 0 first)."""
    out = bytearray(FEATURE_REPORT_LEN)
    for index, value in values.items():
        out[index] = value
    return bytes(out)


def _int_auto(text: str) -> int:
    return int(text, 0)


class HydraDriver(DeviceDriver):
    """Both Hydra controllers: position (m), orientation, buttons/joystick/trigger extras."""

    model: ClassVar[str] = "hydra"
    transport_kind: ClassVar[str] = "hid"
    has_position: ClassVar[bool] = True

    def __init__(self, name: str, settings: Mapping[str, Any]) -> None:
        merged = {**DEFAULTS, **{k: v for k, v in settings.items() if v is not None}}
        super().__init__(name, merged)
        self.initial_wait = float(merged["initial_wait"])
        self.mode_switch_wait = float(merged["mode_switch_wait"])
        if self.initial_wait < 0 or self.mode_switch_wait <= 0:
            raise ValueError("initial_wait must be >= 0 and mode_switch_wait > 0")
        self.restore_gamepad = bool(merged["restore_gamepad"])
        self.decoder = self.decoder_for(name, merged, faults=self.faults)
        #: whether this driver switched the base out of gamepad mode.
        self.switched_mode = False
        self.serial_number: str | None = None

    @property
    def sensor_count(self) -> int:
        return 2

    def link_settings(self) -> dict[str, Any]:
        """The ``HidLink`` settings (``path``, or ``vendor_id``/``product_id``)."""
        return self.link_settings_from(self.settings)

    @staticmethod
    def link_settings_from(settings: Mapping[str, Any]) -> dict[str, Any]:
        merged = {**DEFAULTS, **{k: v for k, v in settings.items() if v is not None}}
        if merged["path"]:
            return {"path": merged["path"]}
        return {"vendor_id": int(merged["vid"]), "product_id": int(merged["pid"])}

    # -- life cycle -----------------------------------------------------------------------

    def initialise(self, link: ReportLink) -> None:
        self.decoder.reset()
        self.switched_mode = False
        self._read_serial(link)
        if self._wait_for_report(link, self.initial_wait):
            log.info("%s: Hydra already in motion-controller mode", self.name)
            return
        link.send_feature_report(mode_command(MOTION_MODE))
        link.get_feature_report(0, FEATURE_REPORT_LEN)
        self.switched_mode = True
        if not self._wait_for_report(link, self.mode_switch_wait):
            raise DeviceError(
                f"{self.name}: no motion report {self.mode_switch_wait:g} s after the "
                "mode-switch feature report (is this the data interface?)")

    def start_streaming(self, link: ReportLink) -> None:
        # Motion-controller mode streams by itself.
        return None

    def read_frames(self, link: ReportLink, timeout: float) -> list[SensorFrame]:
        report = link.read(READ_SIZE, max(1, int(timeout * 1000)))
        if not report:
            return []
        frames = self.decoder.feed(report, link.received_ns or time.monotonic_ns())
        if self.decoder.reconnect_needed:
            raise DeviceError(f"{self.name}: input report of {len(report)} bytes, expected "
                              f"{REPORT_SIZE}: reconnecting")
        return frames

    def shutdown(self, link: ReportLink) -> None:
        if self.switched_mode and self.restore_gamepad:
            link.send_feature_report(mode_command(GAMEPAD_MODE))
            self.switched_mode = False

    def _wait_for_report(self, link: ReportLink, seconds: float) -> bool:
        """Whether a 52-byte report arrives within ``seconds``; a wrong size is an error."""
        deadline = time.monotonic() + seconds
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            report = link.read(READ_SIZE, max(1, int(left * 1000)))
            if not report:
                continue
            if len(report) == REPORT_SIZE:
                return True
            self.faults.count("bad_report_size", f"{len(report)} bytes in the handshake")
            raise DeviceError(f"{self.name}: handshake got a {len(report)}-byte report")

    def _read_serial(self, link: ReportLink) -> None:
        """The serial number, 17 characters at offset 216 of feature report 0 (VRPN)."""
        try:
            feature = link.get_feature_report(0, 255)
        except Exception as exc:  # informative only: a failure must not stop the handshake
            log.debug("%s: no serial number: %s", self.name, exc)
            return
        if len(feature) >= 216 + 17:
            self.serial_number = feature[216:233].split(b"\0")[0].decode("ascii", "replace")
            log.info("%s: Razer Hydra serial %s", self.name, self.serial_number)

    # -- settings -------------------------------------------------------------------------

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        g = parser.add_argument_group("Razer Hydra")
        g.add_argument("--path", default=None,
                       help="HID path of the data interface (interface 0)")
        g.add_argument("--vid", type=_int_auto, default=VENDOR_ID, help="USB vendor id")
        g.add_argument("--pid", type=_int_auto, default=PRODUCT_ID, help="USB product id")
        g.add_argument("--frame", choices=FRAMES, default="device",
                       help="device: as reported; x-flip: y and z negated (VRPN style)")
        g.add_argument("--hemisphere-tracking", action=argparse.BooleanOptionalAction,
                       default=True, help="resolve the field's point symmetry as VRPN does")
        g.add_argument("--max-speed", type=float, default=20.0,
                       help="reject positions moving faster, m/s (0: off)")

    @classmethod
    def settings_from_args(cls, args: argparse.Namespace) -> dict[str, Any]:
        keys = ("path", "vid", "pid", "frame", "hemisphere_tracking", "max_speed")
        return {k: getattr(args, k) for k in keys
                if hasattr(args, k) and getattr(args, k) is not None}

    @classmethod
    def decoder_for(cls, name: str, settings: Mapping[str, Any],
                    faults: FaultCounter | None = None) -> HydraDecoder:
        """A decoder with ``feed(report, received_ns)``."""
        merged = {**DEFAULTS, **{k: v for k, v in settings.items() if v is not None}}
        return decoder_from_settings(name, merged, faults=faults)
