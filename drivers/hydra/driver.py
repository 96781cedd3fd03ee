"""Driver of the Razer Hydra over USB HID (entry point ``hydra``), as VRPN drives it.

Handshake (docs/devices/hydra.md#hydra-mode-report): listen up to ``initial_wait`` s for
a 52-byte report (the base may already be in motion-controller mode); otherwise send the
91-byte feature report 0 that selects motion-controller mode, read feature report 0 back,
and wait up to ``mode_switch_wait`` s for the first report. A report of any other size means the
device's mode was changed behind the driver's back: the driver raises ``DeviceError`` and
``Device`` closes and reopens the link (VRPN reconnects the same way). On shutdown a base
that was switched by the driver is put back in gamepad mode.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from mocapd.drivers.device_driver import DeviceDriver, DeviceError
from mocapd.drivers.frame import SensorFrame
from mocapd.drivers.hydra.codec import FRAMES, REPORT_SIZE, HydraDecoder
from mocapd.drivers.settings import DriverSettings, setting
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

def mode_command(values: Mapping[int, int]) -> bytes:
    """The 91-byte feature report for a mode (report id 0 first)."""
    out = bytearray(FEATURE_REPORT_LEN)
    for index, value in values.items():
        out[index] = value
    return bytes(out)


def _int_auto(text: str) -> int:
    return int(text, 0)


@dataclass(frozen=True)
class HydraSettings(DriverSettings):
    """The Hydra's settings (config keys; CLI options use dashes)."""

    driver_model: ClassVar[str] = "hydra"

    path: str | None = setting(None, "HID path of the data interface (interface 0)")
    vid: int = setting(VENDOR_ID, "USB vendor id", cli_type=_int_auto, minimum=0,
                       maximum=0xFFFF)
    pid: int = setting(PRODUCT_ID, "USB product id", cli_type=_int_auto, minimum=0,
                       maximum=0xFFFF)
    frame: str = setting("device", "device: as reported; x-flip: y and z negated (VRPN "
                         "style)", choices=FRAMES)
    hemisphere_tracking: bool = setting(True, "resolve the field's point symmetry as VRPN "
                                        "does")
    max_speed: float = setting(20.0, "reject positions moving faster (0: off)", minimum=0.0,
                               unit="m/s")
    rate: float = setting(250.0, "the report rate (plausibility time step)", minimum=0.0,
                          exclusive_minimum=True, unit="Hz")
    initial_wait: float = setting(1.0, "listen this long for a report before switching "
                                  "the mode", minimum=0.0, unit="s")
    mode_switch_wait: float = setting(5.0, "longest wait for a report after the mode "
                                      "switch", minimum=0.0, exclusive_minimum=True, unit="s")
    restore_gamepad: bool = setting(True, "put a base the driver switched back in gamepad "
                                    "mode on shutdown")


class HydraDriver(DeviceDriver):
    """Both Hydra controllers: position (m), orientation, buttons/joystick/trigger extras."""

    model: ClassVar[str] = "hydra"
    transport_kind: ClassVar[str] = "hid"
    has_position: ClassVar[bool] = True

    settings_type: ClassVar[type[HydraSettings]] = HydraSettings
    settings_title: ClassVar[str] = "Razer Hydra"

    def __init__(self, name: str, settings: Mapping[str, Any]) -> None:
        self.config = HydraSettings.from_mapping(settings)
        super().__init__(name, self.config.as_dict())
        self.initial_wait = self.config.initial_wait
        self.mode_switch_wait = self.config.mode_switch_wait
        self.restore_gamepad = self.config.restore_gamepad
        self.decoder = self._decoder_of(name, self.config, self.faults)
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
        """The ``HidLink`` settings that driver settings name."""
        cfg = HydraSettings.from_mapping(settings)
        if cfg.path:
            return {"path": cfg.path}
        return {"vendor_id": cfg.vid, "product_id": cfg.pid}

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
    def decoder_for(cls, name: str, settings: Mapping[str, Any]) -> HydraDecoder:
        """A decoder with ``feed(report, received_ns)``."""
        return cls._decoder_of(name, HydraSettings.from_mapping(settings), None)

    @staticmethod
    def _decoder_of(name: str, cfg: HydraSettings,
                    faults: FaultCounter | None) -> HydraDecoder:
        return HydraDecoder(name, frame=cfg.frame, hemisphere_tracking=cfg.hemisphere_tracking,
                            max_speed=cfg.max_speed, rate_hz=cfg.rate, faults=faults)
