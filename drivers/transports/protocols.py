"""What a driver may call on a link, per link shape.

Drivers and ``Device`` type their link arguments with these protocols, so any object
with the same methods serves: the shipped links, the recorder's wrappers, a test double.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    import can


@runtime_checkable
class Link(Protocol):
    """What every link has: the host time of the last receive, ``close`` and ``cancel``."""

    #: ``time.monotonic_ns()`` when the last read or receive returned data (0: none yet).
    received_ns: int

    def close(self) -> None:
        """Close the link (idempotent)."""
        ...

    def cancel(self) -> None:
        """From another thread: make the pending and next operations raise ``LinkClosed``."""
        ...


@runtime_checkable
class ByteLink(Link, Protocol):
    """A byte stream (a serial port, a pty, a socket URL)."""

    def read(self, size: int, timeout: float) -> bytes:
        """Up to ``size`` bytes, waiting at most ``timeout`` s for the first; ``b""`` if none."""
        ...

    def write(self, data: bytes) -> None:
        """Send all of ``data``."""
        ...

    def reset_input_buffer(self) -> None:
        """Discard bytes received but not read yet."""
        ...

    def set_rts(self, level: bool) -> bool:
        """Drive RTS; False where the port has no modem lines (a pty)."""
        ...


@runtime_checkable
class MessageLink(Link, Protocol):
    """A CAN bus: whole messages in and out."""

    def recv(self, timeout: float) -> can.Message | None:
        """The next message within ``timeout`` s, or None."""
        ...

    def send(self, msg: can.Message, timeout: float | None = 1.0) -> None:
        """Transmit one message."""
        ...


@runtime_checkable
class ReportLink(Link, Protocol):
    """A USB HID device: input, output and feature reports."""

    def read(self, size: int, timeout_ms: int) -> bytes:
        """One input report (up to ``size`` bytes) within ``timeout_ms``, or ``b""``."""
        ...

    def write(self, data: bytes) -> None:
        """Send an output report (first byte: report id)."""
        ...

    def send_feature_report(self, data: bytes) -> None:
        """Send a feature report (first byte: report id)."""
        ...

    def get_feature_report(self, report_id: int, size: int) -> bytes:
        """Read feature report ``report_id``."""
        ...
