"""USB HID link over cython-hidapi's ``hid.device`` (the ``hidapi`` wheel), through a seam.

The ``hid`` module is an argument (``hid_module``) so tests inject a double with the
methods and error behaviour of ``hid.device``: ``OSError`` on open/read failures,
``ValueError`` when not open, and -1 (no exception) from ``write`` and
``send_feature_report`` on failure. cython-hidapi's ``read(size, 0)`` blocks without
limit; this link never passes 0 (a poll is a 1 ms wait).
"""

from __future__ import annotations

import logging
import time
from types import ModuleType
from typing import Any

from mocapd.drivers.transports.errors import (
    LinkClosed,
    LinkLost,
    LinkSettingsError,
    PortNotFound,
)
from mocapd.drivers.transports.link_base import LinkBase

log = logging.getLogger(__name__)


class HidLink(LinkBase):
    """One open HID device, by ``vendor_id``/``product_id`` (and ``serial_number``) or by
    ``path`` (bytes or str, as ``hid.enumerate()`` reports it).

    hidapi reports no reason when an open fails; the error names the device and lists
    the usual causes (not plugged in, no udev permission, held by another program).
    """

    kind = "hid"

    def __init__(self, vendor_id: int | None = None, product_id: int | None = None, *,
                 serial_number: str | None = None, path: bytes | str | None = None,
                 nonblocking: bool = False, hid_module: ModuleType | Any = None) -> None:
        if hid_module is None:
            import hid as hid_module  # the cython-hidapi wheel ("hidapi" on PyPI)
        if path is None and (vendor_id is None or product_id is None):
            raise LinkSettingsError("HID link needs vendor_id and product_id, or path")
        self.received_ns = 0
        self._closed = False
        self._cancelled = False
        if path is not None:
            self._path = path.encode() if isinstance(path, str) else bytes(path)
            self.name = f"hid:{self._path.decode(errors='replace')}"
        else:
            self._path = None
            self.name = f"hid:{int(vendor_id):04x}:{int(product_id):04x}" + (
                f":{serial_number}" if serial_number else "")
        self._dev = hid_module.device()
        try:
            if self._path is not None:
                self._dev.open_path(self._path)
            else:
                self._dev.open(int(vendor_id), int(product_id), serial_number)
        except OSError as exc:
            raise PortNotFound(
                f"{self.name}: could not open HID device ({exc}): not plugged in, no "
                "permission on its hidraw node (udev rule), or opened by another program"
            ) from exc
        if nonblocking:
            self._dev.set_nonblocking(1)
        log.debug("opened %s", self.name)

    def read(self, size: int, timeout_ms: int) -> bytes:
        """One input report (up to ``size`` bytes) within ``timeout_ms``, or ``b""``.

        Raises ``LinkLost`` when the device went away (hidapi's read error).
        """
        dev = self._checked()
        try:
            data = dev.read(size, max(1, int(timeout_ms)))
        except ValueError as exc:
            raise LinkClosed(f"{self.name}: link is closed") from exc
        except OSError as exc:
            raise LinkLost(f"{self.name}: HID device lost: {exc}") from exc
        if data:
            self.received_ns = time.monotonic_ns()
        elif self._cancelled:
            raise LinkClosed(f"{self.name}: link cancelled")
        return bytes(data)

    def write(self, data: bytes) -> None:
        """Send an output report (first byte: report id, 0 if the device has none)."""
        self._result(self._call("write", bytes(data)), "write")

    def send_feature_report(self, data: bytes) -> None:
        """Send a feature report (first byte: report id)."""
        self._result(self._call("send_feature_report", bytes(data)), "send_feature_report")

    def get_feature_report(self, report_id: int, size: int) -> bytes:
        """Read feature report ``report_id`` (the reply starts with the report id)."""
        return bytes(self._call("get_feature_report", int(report_id), int(size)))

    def strings(self) -> dict[str, str | None]:
        """Manufacturer, product and serial number strings (None where the device fails)."""
        out: dict[str, str | None] = {}
        for key, method in (("manufacturer", "get_manufacturer_string"),
                            ("product", "get_product_string"),
                            ("serial_number", "get_serial_number_string")):
            try:
                out[key] = self._call(method)
            except LinkLost:
                out[key] = None
        return out

    def _close_handle(self) -> None:
        self._dev.close()

    def _checked(self) -> Any:
        self._check_open()
        return self._dev

    def _call(self, method: str, *args: Any) -> Any:
        dev = self._checked()
        try:
            return getattr(dev, method)(*args)
        except ValueError as exc:
            raise LinkClosed(f"{self.name}: link is closed") from exc
        except OSError as exc:
            raise LinkLost(f"{self.name}: HID {method} failed: {exc}") from exc

    def _result(self, result: Any, what: str) -> None:
        # hidapi returns -1 instead of raising; the device is gone or refused the report.
        if isinstance(result, int) and result < 0:
            raise LinkLost(f"{self.name}: HID {what} failed (hidapi returned {result})")
