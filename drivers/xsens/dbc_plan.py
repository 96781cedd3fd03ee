"""Per-message decoding plans compiled once from a DBC: ``struct`` in place of cantools.

cantools decodes a message through bitstruct and builds a dict of every signal each time,
a few microseconds a message; a bus of 12 MTi at 100 Hz sends 4800 messages a second. The
DBC stays the single source of truth: :func:`compile_plans` reads each message's signals
(start bit, length, byte order, sign, scale, offset) through cantools at start-up and,
where every signal is a whole number of bytes at a byte boundary (as in the shipped
``xsens_mti.dbc``), compiles one ``struct.Struct`` for the message. Others (bit fields,
multiplexed or container messages, mixed byte orders) keep cantools' own decoding, so a
user's DBC decodes either way. :meth:`MessagePlan.decode` returns exactly what
``cantools`` ``Message.decode(data, decode_choices=False, scaling=...)`` returns.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

#: struct codes of whole-byte integer fields by (length in bits, signed).
_INT_CODES = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h",
              (32, False): "I", (32, True): "i", (64, False): "Q", (64, True): "q"}
#: struct codes of IEEE float fields by length in bits.
_FLOAT_CODES = {32: "f", 64: "d"}


@dataclass(frozen=True, slots=True)
class MessagePlan:
    """How to decode one DBC message: ``unpack`` gives the raw signal values in the DBC's
    signal order, ``decode`` a cantools-style dict of the scaled (or raw) values."""

    name: str
    frame_id: int
    length: int
    signal_names: tuple[str, ...]
    #: per signal: None where the raw value is the value (cantools' identity conversion),
    #: else (scale, offset) as cantools holds them (int for integer conversions).
    conversions: tuple[tuple[Any, Any] | None, ...]
    #: ``unpack(data) -> tuple`` of raw values; ``data`` must be ``length`` bytes (None
    #: for a signal the payload does not carry, e.g. of another multiplexer value).
    unpack: Callable[[Any], tuple[Any, ...]]
    #: True when ``unpack`` is a compiled ``struct`` (False: cantools' decoding).
    compiled: bool
    #: the cantools message (``decode`` of a plan that is not compiled is its own).
    message: Any = None

    def decode(self, data: Any, scaling: bool = True) -> dict[str, Any]:
        """The signals of ``data`` by name, as cantools decodes them (no choice strings)."""
        if not self.compiled:
            return dict(self.message.decode(bytes(data), decode_choices=False,
                                            scaling=scaling))
        raw = self.unpack(data)
        if not scaling:
            return dict(zip(self.signal_names, raw, strict=True))
        return {name: value if conv is None else value * conv[0] + conv[1]
                for name, value, conv in zip(self.signal_names, raw, self.conversions,
                                             strict=True)}


def _conversion(signal: Any) -> tuple[Any, Any] | None:
    """(scale, offset) of a signal as cantools applies them, None for the identity."""
    conv = signal.conversion
    conv = getattr(conv, "_conversion", conv)  # a conversion with choices wraps the linear one
    if type(conv).__name__ == "IdentityConversion":
        return None
    return conv.scale, conv.offset


def _field(signal: Any) -> tuple[int, str, str] | None:
    """(byte offset, struct code, byte order char) of a byte-aligned signal, else None."""
    if signal.multiplexer_ids or signal.is_multiplexer:
        return None
    if signal.conversion.is_float:
        code = _FLOAT_CODES.get(signal.length)
    else:
        code = _INT_CODES.get((signal.length, bool(signal.is_signed)))
    if code is None:
        return None
    if signal.byte_order == "big_endian":
        # DBC (sawtooth) numbering: a big-endian field starts at its byte's top bit.
        if signal.start % 8 != 7:
            return None
        return signal.start // 8, code, ">"
    if signal.start % 8 != 0:
        return None
    return signal.start // 8, code, "<"


def _compiled_unpack(message: Any) -> Callable[[Any], tuple[Any, ...]] | None:
    """One ``struct`` for the whole message, or None where the layout does not allow it."""
    signals = list(message.signals)
    if not signals or getattr(message, "is_container", False) or message.is_multiplexed():
        return None
    fields = [_field(s) for s in signals]
    if any(f is None for f in fields):
        return None
    orders = {f[2] for f in fields if f is not None and struct.calcsize(f[1]) > 1}
    if len(orders) > 1:
        return None
    order = orders.pop() if orders else ">"
    placed = sorted(((f[0], i, f[1]) for i, f in enumerate(fields) if f is not None))
    fmt, at = order, 0
    for offset, _, code in placed:
        if offset < at:
            return None  # overlapping signals
        fmt += "x" * (offset - at) + code
        at = offset + struct.calcsize(code)
    if at > message.length:
        return None
    unpack = struct.Struct(fmt).unpack_from
    perm = [i for _, i, _ in placed]
    if perm == list(range(len(signals))):
        return unpack
    back = [perm.index(i) for i in range(len(signals))]
    return lambda data: tuple(values[j] for values in (unpack(data),) for j in back)


def _cantools_unpack(message: Any) -> Callable[[Any], tuple[Any, ...]]:
    names = [s.name for s in message.signals]

    def unpack(data: Any) -> tuple[Any, ...]:
        values = message.decode(bytes(data), decode_choices=False, scaling=False)
        return tuple(values.get(n) for n in names)

    return unpack


def plan_for(message: Any, *, compiled: bool = True) -> MessagePlan:
    """The decoding plan of one cantools ``Message`` (``compiled=False``: cantools' own
    decoding, the reference the compiled plans are checked against)."""
    unpack = _compiled_unpack(message) if compiled else None
    compiled = unpack is not None
    return MessagePlan(
        name=message.name, frame_id=message.frame_id, length=message.length,
        signal_names=tuple(s.name for s in message.signals),
        conversions=tuple(_conversion(s) for s in message.signals),
        unpack=unpack if unpack is not None else _cantools_unpack(message),
        compiled=compiled, message=message)


def compile_plans(messages: Iterable[Any], *, compiled: bool = True) -> dict[str, MessagePlan]:
    """Plans of cantools messages by message name."""
    return {m.name: plan_for(m, compiled=compiled) for m in messages}
