"""Raw traffic recording: the serial/HID capture format, CAN logs, recording links.

- ``opening``: ``read_capture(path)`` opens any of them (and raw byte dumps), picking
  the reader by content and suffix; what commands that read captures call.
- ``format``: ``.mcr``/``.mcr.gz`` captures (``CaptureWriter``, ``open_capture``).
- ``can_log``: CAN captures in python-can's candump/ASC formats with a JSON sidecar.
- ``recorder``: link wrappers that record both directions (``recording_wrapper``).
"""

from mocapd.drivers.capture.can_log import CanCaptureReader, CanCaptureWriter, open_can_capture
from mocapd.drivers.capture.format import (
    CaptureError,
    CaptureHeader,
    CaptureReader,
    CaptureRecord,
    CaptureWriter,
    CorruptCaptureError,
    Direction,
    HidKind,
    NotACaptureError,
    RecordType,
    open_capture,
)
from mocapd.drivers.capture.opening import FORMATS, Capture, detect_format, read_capture
from mocapd.drivers.capture.recorder import Recorder, recording_wrapper

__all__ = [
    "FORMATS",
    "CanCaptureReader",
    "CanCaptureWriter",
    "Capture",
    "CaptureError",
    "CaptureHeader",
    "CaptureReader",
    "CaptureRecord",
    "CaptureWriter",
    "CorruptCaptureError",
    "Direction",
    "HidKind",
    "NotACaptureError",
    "RecordType",
    "Recorder",
    "detect_format",
    "open_can_capture",
    "open_capture",
    "read_capture",
    "recording_wrapper",
]
