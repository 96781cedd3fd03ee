"""Link wrappers that record both directions of a device's traffic.

A recording link has the methods of the link it wraps (``mocapd.drivers.transports``)
and writes every byte, report or frame that crosses it to a capture, stamped with the
host's monotonic clock: reads with the link's ``received_ns``, writes with the time just
before the bytes are handed to the link. Writes are recorded *before* they are sent, so
in the file a command always precedes the reply it causes, even when another thread
reads. Link events (open, close, input flush, RTS) are recorded as event records.

``Device`` takes a ``link_wrapper``: :func:`recording_wrapper` returns a :class:`Recorder`
that wraps every link the device opens (one capture across reconnects) and must be
closed when the device has stopped.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from pathlib import Path
from typing import Any

import can

from mocapd.drivers.capture.can_log import CanCaptureWriter, sidecar_path
from mocapd.drivers.capture.format import (
    CaptureHeader,
    CaptureWriter,
    Direction,
    HidKind,
    encode_feature_request,
)
from mocapd.partial_names import free_partial_name

log = logging.getLogger(__name__)

H2D, D2H = Direction.HOST_TO_DEVICE, Direction.DEVICE_TO_HOST


def _received_ns(link: Any) -> int:
    value = getattr(link, "received_ns", 0)
    return int(value) if value else time.monotonic_ns()


class _Recording:
    """Shared plumbing: attribute forwarding and the close event."""

    def __init__(self, link: Any, writer: Any) -> None:
        self._link = link
        self._writer = writer
        #: records that could not be written (capture closed, disk full...)
        self.record_errors = 0

    def __getattr__(self, name: str) -> Any:
        # Everything not recorded (received_ns, cancel, is_open, baudrate, bus...) is the
        # wrapped link's own.
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self._link, name)

    def _record(self, method: str, *args: Any) -> None:
        """Write to the capture; a failing capture never breaks the device's link."""
        try:
            getattr(self._writer, method)(*args)
        except (OSError, ValueError) as exc:
            self.record_errors += 1
            if self.record_errors == 1:
                log.error("%s: recording to %s failed, traffic no longer recorded: %s",
                          self._link, getattr(self._writer, "path", "?"), exc)

    @property
    def link(self) -> Any:
        """The wrapped link."""
        return self._link

    def __enter__(self) -> Any:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        try:
            self._link.close()
        finally:
            self._event("close")

    def _event(self, event: str, **info: Any) -> None:
        # CAN logs have no place for events; .mcr captures record them.
        if isinstance(self._writer, CaptureWriter) and not self._writer.closed:
            try:
                self._writer.write_event(event, **info)
            except (OSError, ValueError) as exc:
                self.record_errors += 1
                log.debug("event %s not recorded: %s", event, exc)


class RecordingSerialLink(_Recording):
    """A ``SerialLink`` (or anything with its methods) that records both directions."""

    def read(self, size: int, timeout: float) -> bytes:
        data = self._link.read(size, timeout)
        if data:
            self._record("write_serial", D2H, data, _received_ns(self._link))
        return data

    def write(self, data: bytes) -> None:
        t = time.monotonic_ns()
        self._record("write_serial", H2D, bytes(data), t)
        try:
            self._link.write(data)
        except Exception as exc:
            self._event("write_failed", error=str(exc))
            raise

    def reset_input_buffer(self) -> None:
        self._link.reset_input_buffer()
        self._event("reset_input_buffer")

    def set_rts(self, level: bool) -> bool:
        ok = self._link.set_rts(level)
        self._event("rts", level=bool(level), supported=bool(ok))
        return ok


class RecordingHidLink(_Recording):
    """A ``HidLink`` (or anything with its methods) that records every report."""

    def read(self, size: int, timeout_ms: int) -> bytes:
        data = self._link.read(size, timeout_ms)
        if data:
            self._record("write_hid", D2H, HidKind.INPUT, bytes(data), _received_ns(self._link))
        return data

    def write(self, data: bytes) -> Any:
        self._record("write_hid", H2D, HidKind.OUTPUT, bytes(data))
        return self._link.write(data)

    def send_feature_report(self, data: bytes) -> Any:
        self._record("write_hid", H2D, HidKind.FEATURE_SEND, bytes(data))
        return self._link.send_feature_report(data)

    def get_feature_report(self, report_id: int, size: int) -> bytes:
        self._record("write_hid", H2D, HidKind.FEATURE_GET,
                     encode_feature_request(report_id, size))
        data = self._link.get_feature_report(report_id, size)
        self._record("write_hid", D2H, HidKind.FEATURE_GET, bytes(data))
        return data


class RecordingCanLink(_Recording):
    """A ``CanLink`` (or anything with its methods) that logs every frame."""

    def recv(self, timeout: float) -> can.Message | None:
        msg = self._link.recv(timeout)
        if msg is not None:
            self._record("write", msg, D2H, _received_ns(self._link))
        return msg

    def send(self, msg: can.Message, *args: Any, **kwargs: Any) -> None:
        self._record("write", msg, H2D)
        self._link.send(msg, *args, **kwargs)


_WRAPPERS: dict[str, type[_Recording]] = {
    "serial": RecordingSerialLink,
    "hid": RecordingHidLink,
    "can": RecordingCanLink,
}


_FORMAT_SUFFIXES = (".mcr.gz", ".log.gz", ".asc.gz")


def capture_files(path: str | os.PathLike[str], transport: str) -> list[Path]:
    """The files a capture of ``transport`` traffic at ``path`` is made of: the capture,
    and for CAN its JSON sidecar."""
    path = Path(path)
    return [path, sidecar_path(path)] if transport == "can" else [path]


def _format_suffix(name: str) -> str:
    """The end of a capture's name its writer reads the format from (``.mcr.gz``)."""
    lower = name.lower()
    for suffix in _FORMAT_SUFFIXES:
        if lower.endswith(suffix) and len(name) > len(suffix):
            return name[-len(suffix):]
    suffixes = Path(name).suffixes
    if len(suffixes) >= 2 and suffixes[-1].lower() == ".gz":
        return "".join(suffixes[-2:])
    return Path(name).suffix


def partial_path(path: str | os.PathLike[str], transport: str) -> Path:
    """A free name beside ``path`` to record into until the recording replaces it:
    ``.partial`` before the format suffix (``take.mcr.gz`` -> ``take.partial.mcr.gz``,
    ``bus.log`` -> ``bus.partial.log`` with ``bus.partial.log.json``), numbered
    (``take.partial-2.mcr.gz``) while one of that name is there (an earlier recording's
    that did not end, which is kept)."""
    path = Path(path)
    return free_partial_name(path, _format_suffix(path.name), lambda candidate: any(
        os.path.lexists(p) for p in capture_files(candidate, transport)))


class Recorder:
    """A ``link_wrapper`` for ``Device``: records every link the device opens into one
    capture (``.mcr``/``.mcr.gz`` for serial and HID, ``.log``/``.asc`` for CAN).

    Calling it with a link returns the recording link and records an ``open`` event.
    ``close()`` (or leaving the ``with`` block) flushes and closes the capture; call it
    after the device has stopped.

    A capture that is there (the file, or a CAN capture's sidecar) is refused
    (``FileExistsError``) unless ``overwrite``; with it the recording goes live to a
    partial capture beside it (:func:`partial_path`; ``path`` names it, ``replaces`` the
    capture it is for) and the old capture stays until :meth:`finish` moves the partial
    over it. A process killed before that leaves the old capture and the partial one
    with what was recorded.
    """

    def __init__(self, path: str | os.PathLike[str], header: CaptureHeader, *,
                 overwrite: bool = False) -> None:
        self.header = header
        target = Path(path)
        there = [p for p in capture_files(target, header.transport) if os.path.isfile(p)]
        if there and not overwrite:
            raise FileExistsError(f"{there[0]} exists")
        #: the capture this recording replaces when it ends, or None (it writes ``path``)
        self.replaces: Path | None = target if there else None
        self.path: str | os.PathLike[str] | Path = path
        if there:
            self.path = partial_path(os.path.realpath(target), header.transport)
            overwrite = False  # a free name: an exclusive create
        self.writer: CaptureWriter | CanCaptureWriter
        if header.transport == "can":
            self.writer = CanCaptureWriter(self.path, header, overwrite=overwrite)
        else:
            self.writer = CaptureWriter(self.path, header, overwrite=overwrite)
        self.links_opened = 0

    def __call__(self, link: Any) -> Any:
        kind = getattr(link, "kind", self.header.transport)
        if kind != self.header.transport:
            raise ValueError(f"capture {self.path} records {self.header.transport} traffic, "
                             f"not a {kind} link")
        wrapped = _WRAPPERS[kind](link, self.writer)
        self.links_opened += 1
        wrapped._event("open", link=repr(link))
        log.info("recording %s to %s", link, self.path)
        return wrapped

    def close(self) -> None:
        """Flush and close the capture. Idempotent."""
        self.writer.close()

    def finish(self, keep: bool) -> None:
        """Close the capture and, when it records into a partial one (``replaces``),
        move it over the capture it replaces (``keep``: something was recorded) or
        remove it (the old capture stays). OSError when a move fails: the partial
        capture is then left as it is."""
        self.close()
        if self.replaces is None:
            return
        transport = self.header.transport
        parts = capture_files(self.path, transport)
        if keep:
            for part, target in zip(parts, capture_files(self.replaces, transport),
                                    strict=True):
                os.replace(part, os.path.realpath(target))
        else:
            for part in parts:
                with contextlib.suppress(FileNotFoundError):
                    part.unlink()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def recording_wrapper(path: str | os.PathLike[str], header: CaptureHeader, *,
                      overwrite: bool = False) -> Recorder:
    """A ``link_wrapper`` that records to ``path`` (see :class:`Recorder`)."""
    return Recorder(path, header, overwrite=overwrite)


def record_link(link: Any, writer: CaptureWriter | CanCaptureWriter) -> Any:
    """Wrap one link to record into an open ``writer`` (which the caller closes)."""
    kind = getattr(link, "kind", None)
    if kind is None:
        kind = "can" if isinstance(writer, CanCaptureWriter) else writer.header.transport
    return _WRAPPERS[kind](link, writer)
