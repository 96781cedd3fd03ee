"""One call opens every capture format: read_capture picks the reader by content and suffix."""

from __future__ import annotations

import gzip

import can
import pytest

from mocapd.drivers.capture import (
    CanCaptureWriter,
    CaptureError,
    CaptureHeader,
    CaptureWriter,
    Direction,
    HidKind,
    read_capture,
)

H2D, D2H = Direction.HOST_TO_DEVICE, Direction.DEVICE_TO_HOST


def _serial_capture(path) -> CaptureHeader:
    header = CaptureHeader.new("flock", "serial", {"birds": 1})
    t0 = header.start_monotonic_ns
    with CaptureWriter(path, header) as w:
        w.write_serial(H2D, b"V", monotonic_ns=t0 + 1_000)   # a handshake command
        w.write_serial(D2H, b"ok", monotonic_ns=t0 + 2_000)  # ... and its short reply
        w.write_serial(H2D, b"@", monotonic_ns=t0 + 3_000)   # stream
        w.write_serial(D2H, b"\x80" * 12, monotonic_ns=t0 + 4_000)
        w.write_serial(D2H, b"\x81" * 12, monotonic_ns=t0 + 5_000)
    return header


@pytest.mark.parametrize(("name", "fmt"), [("cap.mcr", "mcr"), ("cap.mcr.gz", "mcr.gz"),
                                           ("no-suffix", "mcr")])
def test_a_serial_capture_gives_the_stream_after_the_handshake(tmp_path, name, fmt):
    path = tmp_path / name
    if name == "no-suffix":  # told apart by content, not by name
        _serial_capture(tmp_path / "x.mcr")
        (tmp_path / "x.mcr").rename(path)
        header = read_capture(path).header
    else:
        header = _serial_capture(path)
    capture = read_capture(path)
    assert (capture.format, capture.transport) == (fmt, "serial")
    assert capture.header.device_model == "flock" and capture.header.settings == {"birds": 1}
    t0 = header.start_monotonic_ns
    assert list(capture.device_chunks()) == [(b"\x80" * 12, t0 + 4_000),
                                             (b"\x81" * 12, t0 + 5_000)]
    assert capture.problem is None


def test_a_hid_capture_gives_its_input_reports(tmp_path):
    path = tmp_path / "hydra.mcr.gz"
    header = CaptureHeader.new("hydra", "hid", {})
    t0 = header.start_monotonic_ns
    with CaptureWriter(path, header) as w:
        w.write_hid(H2D, HidKind.FEATURE_SEND, bytes(91), monotonic_ns=t0 + 10)
        w.write_hid(D2H, HidKind.INPUT, bytes(52), monotonic_ns=t0 + 20)
    capture = read_capture(path)
    assert (capture.format, capture.transport) == ("mcr.gz", "hid")
    assert list(capture.device_chunks()) == [(bytes(52), t0 + 20)]


@pytest.mark.parametrize(("suffix", "fmt"), [(".log", "candump"), (".log.gz", "candump"),
                                             (".asc", "asc"), (".asc.gz", "asc")])
def test_a_can_log_gives_the_received_messages(tmp_path, suffix, fmt):
    path = tmp_path / f"xsens{suffix}"
    header = CaptureHeader.new("xsens-can", "can", {"sensors": 1})
    t0 = header.start_monotonic_ns
    with CanCaptureWriter(path, header) as w:
        w.write(can.Message(arbitration_id=0x7E0, data=b"\x10", is_extended_id=False), H2D,
                t0 + 1_000_000)
        w.write(can.Message(arbitration_id=0x121, data=b"\x01" * 8, is_extended_id=False),
                D2H, t0 + 2_000_000)
    capture = read_capture(path)
    assert (capture.format, capture.transport) == (fmt, "can")
    assert capture.header.device_model == "xsens-can"
    (message, t_ns), = capture.device_chunks()
    assert message.arbitration_id == 0x121 and bytes(message.data) == b"\x01" * 8
    assert t_ns == pytest.approx(t0 + 2_000_000, abs=1_000)


def test_a_candump_log_from_elsewhere_has_no_header(tmp_path):
    path = tmp_path / "bus.log"
    path.write_text("(1700000000.000100) can0 121#0102030405060708\n")
    capture = read_capture(path)
    assert (capture.format, capture.transport, capture.header) == ("candump", "can", None)
    (message, _), = capture.device_chunks()
    assert message.arbitration_id == 0x121


def test_anything_else_is_a_raw_byte_dump(tmp_path):
    path = tmp_path / "port.bin"
    data = bytes(range(256)) * 40
    path.write_bytes(data)
    capture = read_capture(path)
    assert (capture.format, capture.transport, capture.header) == ("raw", "serial", None)
    chunks = list(capture.device_chunks())
    assert b"".join(c for c, _ in chunks) == data and {t for _, t in chunks} == {0}
    _serial_capture(tmp_path / "cap.mcr")
    assert read_capture(tmp_path / "cap.mcr", raw=True).format == "raw"


#: (name, content, reason); gzip's mtime=0: the same bytes in every process that collects
#: them (pytest-xdist's workers must collect the same tests)
UNREADABLE = [
    ("missing.mcr", None, "no such file"),
    ("empty.bin", b"", "empty file"),
    ("torn.mcr.gz", gzip.compress(b"MOCAPD-CAPTURE 1\n" + bytes(64), mtime=0)[:20], "gzip"),
    ("junk.gz", gzip.compress(b"hello", mtime=0), "neither a mocapd capture nor a CAN log"),
    ("notes.log", b"these are my notes\n", "not a candump log"),
    ("new.mcr", b"MOCAPD-CAPTURE 99\n", "newer than this reader"),
]


@pytest.mark.parametrize(("name", "content", "reason"), UNREADABLE,
                         ids=[name for name, _, _ in UNREADABLE])
def test_an_unreadable_file_is_one_line_naming_it(tmp_path, name, content, reason):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(CaptureError) as info:
        read_capture(path)
    text = str(info.value)
    assert "\n" not in text and text.startswith(str(path)) and reason in text


def test_a_directory_is_not_a_capture(tmp_path):
    with pytest.raises(CaptureError, match="not a regular file"):
        read_capture(tmp_path)
