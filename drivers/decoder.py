"""The one shape of a device's stream decoder, whatever the transport.

A decoder is fed what its link delivers, one chunk at a time: bytes for a serial port
(any split: a record may straddle two chunks), one input report for a HID device, one
``can.Message`` for a CAN bus. It returns the frames that chunk completed, counts bad
input in ``faults`` and never raises on it.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from mocapd.drivers.frame import SensorFrame
from mocapd.faults import FaultCounter


@runtime_checkable
class Decoder(Protocol):
    """A streaming decoder: ``feed(chunk, received_ns) -> list[SensorFrame]``."""

    faults: FaultCounter

    def feed(self, chunk: Any, received_ns: int) -> list[SensorFrame]:
        """Decode one chunk received at host time ``received_ns`` (monotonic ns).

        ``chunk`` is ``bytes`` (serial), one report's bytes (HID) or one
        ``can.Message`` (CAN). Returns the frames it completed, maybe none.
        """
        ...
