"""The shape of a simulated serial device: a command state machine with no I/O and no clock.

A server (``simulators.pty_server``) owns the pseudo-terminal, the clock and the UART
pacing; the state machine only answers "the host sent these bytes at time t" and
"what would you transmit now". Keeping I/O out makes every device testable in-process
and lets one server, fault injector and recorder serve all devices.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod


def require_positive(**values: float) -> None:
    """ValueError naming the first of ``values`` that is not a finite number > 0 (a rate,
    a line rate: NaN passes every comparison, so it is refused by name too)."""
    for name, value in values.items():
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a finite number > 0, not {value!r}")


def require_non_negative(**values: float) -> None:
    """ValueError naming the first of ``values`` that is not a finite number >= 0."""
    for name, value in values.items():
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, not {value!r}")


class SimulatedSerialDevice(ABC):
    """A serial tracker's behaviour as seen from its RS-232 connector.

    Subclasses encode records on their own (never with a driver's decoder).
    Times are seconds on the server's monotonic clock.
    """

    #: The line rate the device is configured for (DIP switches / factory setting);
    #: the server paces transmitted bytes at 10 bits per byte (8N1).
    baudrate: int = 115200

    @abstractmethod
    def receive(self, data: bytes, now: float) -> None:
        """Bytes from the host arrived at ``now``."""

    @abstractmethod
    def transmit(self, now: float, tx_backlog: int) -> bytes:
        """Bytes the device hands to its UART at ``now``.

        ``tx_backlog`` is how many earlier bytes are still waiting in the UART (not yet
        on the wire). A device that measures at a fixed rate skips a measurement while
        its previous record is still being sent, as real trackers do, so the host sees
        the link's rate, not an ever-growing backlog.
        """

    @abstractmethod
    def next_deadline(self, now: float) -> float | None:
        """The earliest time ``transmit`` may return bytes without new input (None: idle)."""

    def reset(self, now: float) -> None:
        """Power-on / hardware reset (RTS pulse where the device has one)."""
        return None

    def power_on(self, now: float) -> None:
        """Start the device's clock at ``now`` (by default it starts with the first call,
        so devices that share a sensor source's time are powered together with this)."""
        self.receive(b"", now)
