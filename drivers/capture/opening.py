"""One call opens any recorded traffic: ``read_capture(path)`` -> ``Capture``.

The reader is picked by content and suffix:

- a mocapd capture (``.mcr``, serial or HID) starts with its magic line, a ``.mcr.gz``
  with gzip data holding that line (told apart by content, whatever the name);
- a CAN capture is a candump log (``.log``, ``.log.gz``) or a Vector ASC file (``.asc``,
  ``.asc.gz``), read by python-can, with its ``.json`` sidecar when it has one (python-can
  picks its log reader by suffix, so a CAN log must keep its suffix);
- anything else is a raw byte dump of a serial port (``raw=True`` forces that reading).

Whatever the format, a ``Capture`` says what it holds (``format``, ``transport``,
``header``) and gives what the device sent as its decoder takes it
(``device_chunks()``: bytes, reports or ``can.Message`` with their host times). A file
that cannot be read raises ``CaptureError`` with a one-line reason.
"""

from __future__ import annotations

import gzip
import os
import re
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mocapd.drivers.capture.can_log import CanCaptureReader
from mocapd.drivers.capture.format import (
    MAGIC,
    CaptureError,
    CaptureHeader,
    CaptureReader,
    Direction,
    HidKind,
    RecordType,
)

#: the formats ``read_capture`` tells apart
FORMATS = ("mcr", "mcr.gz", "candump", "asc", "raw")

_GZIP = b"\x1f\x8b"
_RAW_CHUNK = 4096
_SNIFF = 256
_CANDUMP_LINE = re.compile(rb"^\s*\(\d+(\.\d+)?\)\s+\S+\s+[0-9A-Fa-f]+#")
_CAN_SUFFIXES = {".log": "candump", ".log.gz": "candump", ".asc": "asc", ".asc.gz": "asc"}


class Capture:
    """Recorded traffic of one device, whatever its file format.

    Attributes:
        path: the file.
        format: one of ``FORMATS``.
        transport: ``"serial"``, ``"hid"`` or ``"can"`` (a raw dump is serial).
        header: the device model, settings and start time; None for a raw dump and for
            a CAN log without its sidecar.
        reader: the format's own reader (``CaptureReader`` or ``CanCaptureReader``;
            None for a raw dump), for what replays need of it.
    """

    def __init__(self, path: Path, fmt: str, reader: CaptureReader | CanCaptureReader | None
                 ) -> None:
        self.path = path
        self.format = fmt
        self.reader = reader
        self.header: CaptureHeader | None = reader.header if reader is not None else None
        if fmt in ("candump", "asc"):
            self.transport = "can"
        elif self.header is not None:
            self.transport = self.header.transport
        else:
            self.transport = "serial"

    @property
    def problem(self) -> str | None:
        """Why reading stopped early (a torn tail, an unparsable line), if it did."""
        return getattr(self.reader, "problem", None)

    def device_chunks(self) -> Iterator[tuple[Any, int]]:
        """What the device sent, as its decoder's ``feed`` takes it, with host times (ns).

        Serial: the bytes of the stream. The replies to the handshake's commands are left
        out (the live driver reads those itself; fed to a decoder they would count as
        framing faults): the stream is the longest run of device bytes between two host
        commands. A raw dump is all stream, in chunks, at time 0. HID: the input reports.
        CAN: the messages the host received.
        """
        if self.format == "raw":
            yield from self._raw_chunks()
        elif isinstance(self.reader, CanCaptureReader):
            start = int(self.header.start_monotonic_ns) if self.header is not None else 0
            for rec in self.reader:
                if rec.direction is Direction.DEVICE_TO_HOST:
                    yield rec.message, start + round(rec.t * 1e9)
        elif self.reader is not None:
            start = int(self.reader.header.start_monotonic_ns)
            if self.transport == "serial":
                yield from self._serial_stream(self.reader, start)
            else:
                for rec in self.reader:
                    if rec.type is RecordType.HID and rec.kind is HidKind.INPUT:
                        yield rec.payload, start + rec.t_ns

    def _raw_chunks(self) -> Iterator[tuple[bytes, int]]:
        with self.path.open("rb") as f:
            while chunk := f.read(_RAW_CHUNK):
                yield chunk, 0

    @staticmethod
    def _serial_stream(reader: CaptureReader, start: int) -> Iterator[tuple[bytes, int]]:
        stream_from = _stream_start(reader)
        host_records = 0
        for rec in reader:
            if rec.type is not RecordType.SERIAL:
                continue
            if rec.direction is Direction.HOST_TO_DEVICE:
                host_records += 1
            elif host_records >= stream_from:
                yield rec.payload, start + rec.t_ns


def _stream_start(reader: CaptureReader) -> int:
    """How many host records precede the longest run of device bytes."""
    best, best_bytes, hosts, run = 0, -1, 0, 0
    for rec in reader:
        if rec.type is not RecordType.SERIAL:
            continue
        if rec.direction is Direction.HOST_TO_DEVICE:
            if run > best_bytes:
                best, best_bytes = hosts, run
            hosts += 1
            run = 0
        else:
            run += len(rec.payload)
    if run > best_bytes:
        best = hosts
    return best


def read_capture(path: str | os.PathLike[str], *, raw: bool = False,
                 strict: bool = False) -> Capture:
    """Open recorded traffic of any supported format (see the module's docstring).

    ``raw``: read the file as a raw serial byte dump whatever it looks like. ``strict``:
    a damaged ``.mcr`` record raises ``CorruptCaptureError`` instead of ending the
    iteration. Raises ``CaptureError`` (one line, naming the file) when the file cannot
    be read as any of them.
    """
    path = Path(path)
    fmt = "raw" if raw else detect_format(path)
    if raw:
        _sniff(path)
    try:
        if fmt == "raw":
            return Capture(path, fmt, None)
        if fmt in ("mcr", "mcr.gz"):
            return Capture(path, fmt, CaptureReader(path, strict=strict))
        return Capture(path, fmt, CanCaptureReader(path))
    except CaptureError:
        raise
    except (ValueError, OSError) as exc:
        raise CaptureError(_one_line(f"{path}: cannot read the {fmt} capture: {exc}")
                           ) from exc


def detect_format(path: str | os.PathLike[str]) -> str:
    """Which of ``FORMATS`` the file at ``path`` is; ``CaptureError`` if unreadable."""
    path = Path(path)
    start = _sniff(path)
    if start.startswith(MAGIC):
        return "mcr"
    name = path.name.lower()
    can_format = next((f for s, f in _CAN_SUFFIXES.items() if name.endswith(s)), None)
    if start.startswith(_GZIP):
        inner = _gunzip_start(path)
        if inner.startswith(MAGIC):
            return "mcr.gz"
        if can_format is None or not name.endswith(".gz"):
            raise CaptureError(f"{path}: gzip data that is neither a mocapd capture nor a "
                               "CAN log (.log.gz, .asc.gz)")
        start = inner
    if can_format is not None:
        if can_format == "candump" and not _CANDUMP_LINE.match(_first_line(start)):
            raise CaptureError(f"{path}: not a candump log (its first line is "
                               f"{_first_line(start)[:40]!r}); --raw reads it as bytes")
        return can_format
    return "raw"


def _sniff(path: Path) -> bytes:
    """The file's first bytes; ``CaptureError`` for a missing, special or empty file."""
    if not path.exists():
        raise CaptureError(f"{path}: no such file")
    if not path.is_file():
        raise CaptureError(f"{path}: not a regular file")
    try:
        with path.open("rb") as f:
            start = f.read(_SNIFF)
    except OSError as exc:
        raise CaptureError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    if not start:
        raise CaptureError(f"{path}: empty file")
    return start


def _gunzip_start(path: Path) -> bytes:
    try:
        with gzip.open(path, "rb") as f:
            return f.read(_SNIFF)
    except (OSError, EOFError, zlib.error) as exc:
        raise CaptureError(f"{path}: damaged gzip data ({exc})") from exc


def _first_line(data: bytes) -> bytes:
    for line in data.splitlines():
        if line.strip():
            return line
    return b""


def _one_line(text: str) -> str:
    return " ".join(text.split())
