"""CAN captures in python-can's own log formats, with a JSON sidecar for the header.

The traffic goes to a candump log (``.log``) or a Vector ASC file (``.asc``), optionally
gzip-compressed (``.log.gz``, ``.asc.gz``), written by ``can.Logger`` and read back by
``can.LogReader``, so any python-can or can-utils tool reads a mocapd CAN capture.
Direction is python-can's ``is_rx`` flag: ``True`` for frames the host received (device
to host), ``False`` for frames the host sent. Neither format has room for structured
metadata (a candump log has no comment syntax at all), so the device model and settings
live in a sidecar ``<capture>.json`` next to the log (``xsens.log`` ->
``xsens.log.json``), holding the same fields as the header of a ``.mcr`` capture.

Message timestamps are ``start_wall_time + (host monotonic - start_monotonic)``: they
read like wall-clock times (as candump's are) but come from the monotonic clock, so
they never jump. ``CanCaptureReader`` gives each frame's time relative to the capture
start. See ``docs/capture-format.md``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import can

from mocapd.drivers.capture.format import CaptureHeader, Direction

log = logging.getLogger(__name__)

SIDECAR_FORMAT = "mocapd-can-capture"
SIDECAR_VERSION = 1
SUFFIXES = (".log", ".asc", ".log.gz", ".asc.gz")
_START_EVENT = "mocapd capture start"


def sidecar_path(path: str | os.PathLike[str]) -> Path:
    """Where the header of a CAN capture lives: the log's name plus ``.json``."""
    path = Path(path)
    return path.with_name(path.name + ".json")


def _check_suffix(path: Path) -> str:
    name = path.name.lower()
    for suffix in SUFFIXES:
        if name.endswith(suffix):
            return suffix
    raise ValueError(f"{path}: a CAN capture must end in one of {', '.join(SUFFIXES)}")


@dataclass(frozen=True, slots=True)
class CanRecord:
    """One frame of a CAN capture. ``t``: seconds since the capture start."""

    t: float
    direction: Direction
    message: can.Message


class CanCaptureWriter:
    """Writes a CAN capture: frames through ``can.Logger``, the header to the sidecar.

    Each frame is flushed to the OS as it is written, so a killed process loses at most
    the frame being written (python-can's own buffering would keep several kilobytes).
    Thread-safe. Refuses to overwrite an existing log or sidecar unless ``overwrite`` is
    set (both are checked before either is written).
    """

    def __init__(self, path: str | os.PathLike[str], header: CaptureHeader, *,
                 overwrite: bool = False) -> None:
        self.path = Path(path)
        self.format = _check_suffix(self.path)
        if header.transport != "can":
            raise ValueError(f"{path}: header transport is {header.transport!r}, not 'can'")
        if not overwrite:
            for taken in (self.path, sidecar_path(self.path)):
                if taken.exists():
                    raise FileExistsError(f"{taken} exists")
        self.header = header
        self.frames = 0
        self._lock = threading.Lock()
        self._closed = False
        sidecar = header.to_dict()
        sidecar.update(format=SIDECAR_FORMAT, version=SIDECAR_VERSION,
                       log_format="asc" if ".asc" in self.format else "candump")
        tmp = sidecar_path(self.path).with_suffix(".json.tmp")
        try:
            tmp.write_text(json.dumps(sidecar, indent=2, sort_keys=True) + "\n",
                           encoding="utf-8")
            os.replace(tmp, sidecar_path(self.path))
        except BaseException:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise
        self._log = can.Logger(str(self.path))
        if hasattr(self._log, "log_event"):
            # ASC times are relative to the first line: make that line the capture start.
            self._log.log_event(_START_EVENT, timestamp=header.start_wall_time)
            self._flush()

    def timestamp(self, monotonic_ns: int | None = None) -> float:
        """The log timestamp of a host ``time.monotonic_ns()`` value (None: now)."""
        if monotonic_ns is None:
            monotonic_ns = time.monotonic_ns()
        return self.header.start_wall_time + (
            int(monotonic_ns) - self.header.start_monotonic_ns) * 1e-9

    def write(self, message: can.Message, direction: Direction,
              monotonic_ns: int | None = None) -> None:
        """Append ``message`` as sent (host->device) or received (device->host)."""
        msg = can.Message(
            timestamp=self.timestamp(monotonic_ns), arbitration_id=message.arbitration_id,
            is_extended_id=message.is_extended_id, is_remote_frame=message.is_remote_frame,
            is_error_frame=message.is_error_frame, channel=message.channel,
            dlc=message.dlc, data=message.data, is_fd=message.is_fd,
            is_rx=direction is Direction.DEVICE_TO_HOST,
            bitrate_switch=message.bitrate_switch,
            error_state_indicator=message.error_state_indicator,
        )
        with self._lock:
            if self._closed:
                raise ValueError(f"capture {self.path} is closed")
            self._log.on_message_received(msg)
            self._flush()
            self.frames += 1

    def close(self) -> None:
        """Stop the python-can writer (ASC end marker, gzip trailer). Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._log.stop()

    def __enter__(self) -> CanCaptureWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _flush(self) -> None:
        file = getattr(self._log, "file", None)
        if file is not None:
            file.flush()


class CanCaptureReader:
    """Reads a CAN capture with ``can.LogReader``; ``header`` comes from the sidecar.

    Without a sidecar (a plain candump log from elsewhere) ``header`` is None, a warning
    is logged and times are relative to the first frame. A line python-can cannot parse
    ends the iteration with a warning (``problem`` says why); earlier frames are kept.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.format = _check_suffix(self.path)
        if not self.path.exists():
            raise FileNotFoundError(f"{self.path}: no such CAN capture")
        self.header: CaptureHeader | None = None
        self.problem: str | None = None
        side = sidecar_path(self.path)
        if side.exists():
            try:
                data = json.loads(side.read_text(encoding="utf-8"))
                if data.get("format") != SIDECAR_FORMAT:
                    raise ValueError(f"format is {data.get('format')!r}")
                if int(data.get("version", 0)) > SIDECAR_VERSION:
                    raise ValueError(f"sidecar version {data['version']} is newer than "
                                     f"{SIDECAR_VERSION}")
                data = {k: v for k, v in data.items() if k not in ("log_format",)}
                self.header = CaptureHeader.from_dict(data)
            except (ValueError, TypeError, OSError) as exc:
                raise ValueError(f"{side}: bad CAN capture sidecar: {exc}") from exc
        else:
            log.warning("%s: no sidecar %s; device model and settings unknown", self.path,
                        side.name)

    def __iter__(self) -> Iterator[CanRecord]:
        self.problem = None
        base: float | None = None
        if self.header is not None and ".asc" not in self.format:
            base = self.header.start_wall_time
        reader = can.LogReader(str(self.path))
        try:
            it = iter(reader)
            while True:
                try:
                    msg = next(it)
                except StopIteration:
                    return
                except (ValueError, IndexError, KeyError) as exc:
                    self.problem = f"unparsable line: {exc}"
                    log.warning("%s: %s; frames before it are kept", self.path, self.problem)
                    return
                if base is None:
                    # ASC: python-can gives times relative to the start event line.
                    base = 0.0 if ".asc" in self.format else msg.timestamp
                yield CanRecord(msg.timestamp - base,
                                Direction.DEVICE_TO_HOST if msg.is_rx
                                else Direction.HOST_TO_DEVICE, msg)
        finally:
            reader.stop()

    def records(self) -> list[CanRecord]:
        """All frames as a list."""
        return list(self)


def open_can_capture(path: str | os.PathLike[str]) -> CanCaptureReader:
    """Open a CAN capture for reading (see ``CanCaptureReader``)."""
    return CanCaptureReader(path)

