"""The serial/HID capture format: round trips, damage detection, crash safety."""

from __future__ import annotations

import gzip
import json
import logging
import os
import signal
import subprocess
import sys
import textwrap
import zlib

import pytest

from mocapd.drivers.capture.format import (
    VERSION,
    CaptureHeader,
    CaptureReader,
    CaptureVersionError,
    CaptureWriter,
    CorruptCaptureError,
    Direction,
    HidKind,
    NotACaptureError,
    RecordType,
    encode_feature_request,
    encode_record,
    is_capture,
    open_capture,
)

H2D, D2H = Direction.HOST_TO_DEVICE, Direction.DEVICE_TO_HOST


def serial_header(**settings) -> CaptureHeader:
    return CaptureHeader.new("flock", "serial", {"baudrate": 115200, "birds": 12, **settings},
                             sensor_count=12, note="test")


def write_serial_capture(path, n=50) -> list[tuple[Direction, bytes, int]]:
    header = serial_header()
    sent = []
    with CaptureWriter(path, header) as w:
        for i in range(n):
            direction = H2D if i % 5 == 0 else D2H
            data = bytes([i % 256]) * (1 + i % 17) + b"\x80\x00\xff"
            t = header.start_monotonic_ns + 1000 * i
            w.write_serial(direction, data, monotonic_ns=t)
            sent.append((direction, data, 1000 * i))
    return sent


@pytest.mark.parametrize("name", ["cap.mcr", "cap.mcr.gz"])
def test_serial_round_trip(tmp_path, name):
    path = tmp_path / name
    sent = write_serial_capture(path)
    reader = open_capture(path)
    assert reader.version == VERSION
    assert reader.header.device_model == "flock"
    assert reader.header.transport == "serial"
    assert reader.header.settings == {"baudrate": 115200, "birds": 12}
    assert reader.header.sensor_count == 12
    assert reader.header.extra == {"note": "test"}
    assert reader.header.software_version.startswith("mocapd ")
    records = reader.records()
    assert [(r.direction, r.payload, r.t_ns) for r in records] == sent
    assert all(r.type is RecordType.SERIAL and r.kind is HidKind.NONE for r in records)
    assert reader.problem is None
    # Iterating again gives the same records.
    assert [r.payload for r in reader] == [s[1] for s in sent]
    if name.endswith(".gz"):
        with open(path, "rb") as f:
            assert f.read(2) == b"\x1f\x8b"
        with gzip.open(path) as f:
            assert f.read().startswith(b"MOCAPD-CAPTURE 1\n")


@pytest.mark.parametrize("name", ["hid.mcr", "hid.mcr.gz"])
def test_hid_round_trip(tmp_path, name):
    path = tmp_path / name
    header = CaptureHeader.new("hydra", "hid", {"vendor_id": 0x1532, "product_id": 0x0300})
    with CaptureWriter(path, header) as w:
        w.write_hid(H2D, HidKind.FEATURE_SEND, bytes([0, 7, 0, 0]))
        w.write_hid(H2D, HidKind.FEATURE_GET, encode_feature_request(0, 91))
        w.write_hid(D2H, HidKind.FEATURE_GET, bytes(91))
        w.write_hid(H2D, HidKind.OUTPUT, b"\x00\x01")
        for i in range(10):
            w.write_hid(D2H, HidKind.INPUT, bytes([i]) * 52)
        w.write_event("close")
    records = open_capture(path).records()
    kinds = [r.kind for r in records]
    assert kinds[:4] == [HidKind.FEATURE_SEND, HidKind.FEATURE_GET, HidKind.FEATURE_GET,
                         HidKind.OUTPUT]
    assert records[1].feature_request() == (0, 91)
    assert records[2].direction is D2H and records[2].payload == bytes(91)
    inputs = [r for r in records if r.kind is HidKind.INPUT]
    assert [r.payload for r in inputs] == [bytes([i]) * 52 for i in range(10)]
    assert all(r.type is RecordType.HID for r in records[:-1])
    assert records[-1].type is RecordType.EVENT and records[-1].event() == {"event": "close"}
    times = [r.t_ns for r in records]
    assert times == sorted(times) and times[0] >= 0


def test_truncated_tail_warns_and_keeps_earlier_records(tmp_path, caplog):
    path = tmp_path / "cap.mcr"
    sent = write_serial_capture(path)
    data = path.read_bytes()
    path.write_bytes(data[:-5])  # tear the last record
    with caplog.at_level(logging.WARNING):
        reader = open_capture(path)
        records = reader.records()
    assert [r.payload for r in records] == [s[1] for s in sent[:-1]]
    assert reader.problem == "truncated record"
    last_len = 16 + len(sent[-1][1]) + 4
    assert reader.problem_offset == len(data) - last_len
    assert "truncated record at offset" in caplog.text
    with pytest.raises(CorruptCaptureError) as err:
        CaptureReader(path, strict=True).records()
    assert err.value.offset == len(data) - last_len


def test_truncated_gzip_tail_keeps_earlier_records(tmp_path, caplog):
    path = tmp_path / "cap.mcr.gz"
    sent = write_serial_capture(path, n=400)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    with caplog.at_level(logging.WARNING):
        reader = open_capture(path)
        records = reader.records()
    assert 0 < len(records) < len(sent)
    assert [r.payload for r in records] == [s[1] for s in sent[: len(records)]]
    assert reader.problem is not None and "compressed stream damaged" in reader.problem
    assert "records before it are intact" in caplog.text


def test_flipped_byte_is_detected_with_offset(tmp_path, caplog):
    path = tmp_path / "cap.mcr"
    sent = write_serial_capture(path)
    data = bytearray(path.read_bytes())
    # Find record 20 and flip a bit of its payload.
    offsets = [r.offset for r in open_capture(path)]
    data[offsets[20] + 16] ^= 0x04
    path.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING):
        reader = open_capture(path)
        records = reader.records()
    assert [r.payload for r in records] == [s[1] for s in sent[:20]]
    assert reader.problem == "CRC mismatch" and reader.problem_offset == offsets[20]
    assert f"CRC mismatch at offset {offsets[20]}" in caplog.text


def test_flipped_length_byte_is_detected(tmp_path):
    path = tmp_path / "cap.mcr"
    sent = write_serial_capture(path)
    data = bytearray(path.read_bytes())
    offsets = [r.offset for r in open_capture(path)]
    data[offsets[10] + 7] ^= 0x40  # length becomes > 16 MiB
    path.write_bytes(bytes(data))
    reader = open_capture(path)
    assert [r.payload for r in reader] == [s[1] for s in sent[:10]]
    assert reader.problem.startswith("implausible record length")


def test_not_a_capture_and_newer_version_are_rejected(tmp_path):
    junk = tmp_path / "junk.mcr"
    junk.write_bytes(b"\xfa\x80\x00 some flock bytes\n")
    with pytest.raises(NotACaptureError, match="not a mocapd capture"):
        open_capture(junk)
    assert not is_capture(junk)
    newer = tmp_path / "newer.mcr"
    newer.write_bytes(b"MOCAPD-CAPTURE 2\n" + encode_record(
        RecordType.HEADER, H2D, HidKind.NONE, 0, b"{}"))
    with pytest.raises(CaptureVersionError, match="version 2 is newer"):
        open_capture(newer)
    gz = tmp_path / "junk.mcr.gz"
    with gzip.open(gz, "wb") as f:
        f.write(b"hello")
    with pytest.raises(NotACaptureError):
        open_capture(gz)
    empty = tmp_path / "empty.mcr"
    empty.write_bytes(b"")
    with pytest.raises(NotACaptureError):
        open_capture(empty)


def test_damaged_header_is_an_error(tmp_path):
    path = tmp_path / "cap.mcr"
    write_serial_capture(path, n=3)
    data = bytearray(path.read_bytes())
    data[len(b"MOCAPD-CAPTURE 1\n") + 20] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptCaptureError, match="CRC mismatch"):
        open_capture(path)


def test_layout_matches_the_documentation(tmp_path):
    # One record laid out by hand, as docs/capture-format.md describes it.
    path = tmp_path / "cap.mcr"
    header = serial_header()
    with CaptureWriter(path, header) as w:
        w.write_serial(D2H, b"\xc1\x02", monotonic_ns=header.start_monotonic_ns + 1234)
    data = path.read_bytes()
    assert data.startswith(b"MOCAPD-CAPTURE 1\n")
    last = data[-(16 + 2 + 4):]
    body = bytes([2, 1, 0, 0]) + (2).to_bytes(4, "little") + (1234).to_bytes(8, "little") \
        + b"\xc1\x02"
    assert last == body + zlib.crc32(body).to_bytes(4, "little")
    head_start = len(b"MOCAPD-CAPTURE 1\n")
    assert data[head_start] == 1  # header record type
    length = int.from_bytes(data[head_start + 4:head_start + 8], "little")
    doc = json.loads(data[head_start + 16:head_start + 16 + length])
    assert doc["format"] == "mocapd-capture" and doc["version"] == 1
    assert doc["device_model"] == "flock"


def test_unknown_record_type_with_valid_crc_is_skipped(tmp_path):
    path = tmp_path / "cap.mcr"
    write_serial_capture(path, n=2)
    with open(path, "ab") as f:
        f.write(encode_record(99, H2D, HidKind.NONE, 5, b"future"))  # type: ignore[arg-type]
        f.write(encode_record(RecordType.SERIAL, D2H, HidKind.NONE, 6, b"after"))
    reader = open_capture(path)
    payloads = [r.payload for r in reader]
    assert payloads[-1] == b"after" and b"future" not in payloads
    assert reader.skipped_unknown == 1 and reader.problem is None


def test_writer_refuses_to_overwrite(tmp_path):
    path = tmp_path / "cap.mcr"
    write_serial_capture(path, n=1)
    with pytest.raises(FileExistsError):
        CaptureWriter(path, serial_header())
    CaptureWriter(path, serial_header(), overwrite=True).close()
    assert open_capture(path).records() == []


def test_header_requires_known_transport(tmp_path):
    with pytest.raises(ValueError):
        CaptureHeader.new("x", "usb")
    with pytest.raises(ValueError, match="CAN captures use can_log"):
        CaptureWriter(tmp_path / "can.mcr", CaptureHeader.new("xsens-can", "can"))


WRITER_SCRIPT = textwrap.dedent("""
    import sys
    from mocapd.drivers.capture.format import CaptureHeader, CaptureWriter, Direction
    w = CaptureWriter(sys.argv[1], CaptureHeader.new("flock", "serial", {}))
    i = 0
    while True:
        payload = i.to_bytes(4, "little") * (1 + i % 300)
        w.write_serial(Direction(i % 2), payload)
        i += 1
        if i == 2000:
            sys.stdout.write("ready\\n")
            sys.stdout.flush()
""")


@pytest.mark.parametrize("name", ["crash.mcr", "crash.mcr.gz"])
def test_killed_writer_loses_at_most_the_last_record(tmp_path, name):
    path = tmp_path / name
    proc = subprocess.Popen([sys.executable, "-c", WRITER_SCRIPT, str(path)],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline() == "ready\n"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(5)
        proc.stdout.close()
    reader = open_capture(path)
    records = reader.records()
    assert len(records) >= 2000
    for i, r in enumerate(records):
        assert r.payload == i.to_bytes(4, "little") * (1 + i % 300), i
        assert r.direction == Direction(i % 2)
    if name.endswith(".mcr"):
        # Whatever follows the last good record is less than one whole record.
        end = records[-1].offset + 16 + len(records[-1].payload) + 4
        n = len(records)
        assert os.path.getsize(path) - end < 16 + 4 * (1 + n % 300) + 4


def test_flipped_byte_in_gzip_data_keeps_earlier_records(tmp_path, caplog):
    path = tmp_path / "cap.mcr.gz"
    sent = write_serial_capture(path, n=400)
    data = bytearray(path.read_bytes())
    data[len(data) * 3 // 4] ^= 0x10
    path.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING):
        reader = open_capture(path)
        records = reader.records()
    assert len(records) < len(sent)
    assert [r.payload for r in records] == [s[1] for s in sent[: len(records)]]
    assert reader.problem is not None
    assert "records before it are intact" in caplog.text


@pytest.mark.parametrize("suffix", [".log", ".asc", ".log.gz", ".asc.gz"])
def test_can_log_round_trip_through_python_can(tmp_path, suffix):
    import can

    from mocapd.drivers.capture.can_log import (
        CanCaptureWriter,
        open_can_capture,
        sidecar_path,
    )

    path = tmp_path / f"xsens{suffix}"
    header = CaptureHeader.new("xsens-can", "can", {"bitrate": 500000, "ids": "11-bit"},
                               sensor_count=1)
    frames = [
        (H2D, can.Message(arbitration_id=0x7E0, data=b"\x10\x20", is_extended_id=False)),
        (D2H, can.Message(arbitration_id=0x021, data=bytes.fromhex("876410000000030F"),
                          is_extended_id=False)),
        (D2H, can.Message(arbitration_id=0x19FF0021, data=b"\x01" * 8, is_extended_id=True)),
        (H2D, can.Message(arbitration_id=0x123, data=b"", is_extended_id=False)),
    ]
    with CanCaptureWriter(path, header) as w:
        for i, (direction, msg) in enumerate(frames):
            w.write(msg, direction, header.start_monotonic_ns + (i + 1) * 2_500_000)
    assert sidecar_path(path).exists()
    # python-can's own reader sees the direction in is_rx.
    raw = list(can.LogReader(str(path)))
    assert [m.is_rx for m in raw] == [False, True, True, False]
    reader = open_can_capture(path)
    assert reader.header.device_model == "xsens-can"
    assert reader.header.settings == {"bitrate": 500000, "ids": "11-bit"}
    assert reader.header.sensor_count == 1
    records = reader.records()
    assert [r.direction for r in records] == [d for d, _ in frames]
    for r, (_, msg) in zip(records, frames, strict=True):
        assert r.message.arbitration_id == msg.arbitration_id
        assert r.message.is_extended_id == msg.is_extended_id
        assert bytes(r.message.data) == bytes(msg.data)
    assert [r.t for r in records] == pytest.approx([0.0025, 0.005, 0.0075, 0.01], abs=2e-6)


def test_can_log_without_sidecar_and_with_bad_line(tmp_path, caplog):
    from mocapd.drivers.capture.can_log import open_can_capture

    path = tmp_path / "candump.log"
    path.write_text("(1700000000.100000) can0 021#0102 R\n"
                    "(1700000000.200000) can0 7E0#AA T\n"
                    "this is not candump\n"
                    "(1700000000.300000) can0 021#03 R\n")
    with caplog.at_level(logging.WARNING):
        reader = open_can_capture(path)
        records = reader.records()
    assert reader.header is None and "no sidecar" in caplog.text
    assert [(r.direction, bytes(r.message.data)) for r in records] == [
        (D2H, b"\x01\x02"), (H2D, b"\xaa")]
    assert [r.t for r in records] == pytest.approx([0.0, 0.1], abs=1e-6)
    assert reader.problem is not None and "frames before it are kept" in caplog.text


def test_header_with_wrong_field_types_is_an_error(tmp_path):
    path = tmp_path / "cap.mcr"
    doc = {"format": "mocapd-capture", "version": 1, "device_model": "flock",
           "transport": "serial", "settings": {}, "start_monotonic_ns": "soon"}
    path.write_bytes(b"MOCAPD-CAPTURE 1\n" + encode_record(
        RecordType.HEADER, H2D, HidKind.NONE, 0, json.dumps(doc).encode()))
    with pytest.raises(CorruptCaptureError, match="start_monotonic_ns"):
        open_capture(path)
    doc["start_monotonic_ns"] = 5
    doc["settings"] = [1, 2]
    path.write_bytes(b"MOCAPD-CAPTURE 1\n" + encode_record(
        RecordType.HEADER, H2D, HidKind.NONE, 0, json.dumps(doc).encode()))
    with pytest.raises(CorruptCaptureError, match="settings"):
        open_capture(path)
