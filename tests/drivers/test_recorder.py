"""Recording links: both directions of serial, HID and CAN traffic end up in the capture."""

from __future__ import annotations

import time
from pathlib import Path

import can
import pytest
from support import wait_until
from support.tiny_device import TinyDevice

from mocapd.drivers.capture.can_log import open_can_capture
from mocapd.drivers.capture.format import (
    CaptureHeader,
    Direction,
    HidKind,
    RecordType,
    open_capture,
)
from mocapd.drivers.capture.recorder import recording_wrapper
from mocapd.drivers.transports.can_link import CanLink
from mocapd.drivers.transports.hid_link import HidLink
from mocapd.drivers.transports.serial_link import SerialLink
from mocapd.simulators.pty_server import PtySerialServer

H2D, D2H = Direction.HOST_TO_DEVICE, Direction.DEVICE_TO_HOST


def read_n(link, n, timeout=2.0) -> bytes:
    out = bytearray()
    end = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < end:
        out += link.read(n - len(out), 0.1)
    return bytes(out)


def _drained(srv: PtySerialServer, passes: int) -> bool:
    """Whether a TinyDevice has stopped and all it sent in ``passes`` sessions of one
    ``?`` and a stream has left the server."""
    device = srv.device
    return not device.streaming and \
        srv.bytes_to_host == 3 * passes + TinyDevice.record_size * device.counter


def test_serial_both_directions_across_a_reopen(tmp_path):
    path = tmp_path / "tiny.mcr"
    header = CaptureHeader.new("tiny", "serial", {"baudrate": 115200})
    sent, got = bytearray(), bytearray()
    with PtySerialServer(TinyDevice()) as srv, recording_wrapper(path, header) as recorder:
        for passes in (1, 2):  # the second pass is the reconnect of a Device
            link = recorder(SerialLink(srv.path, 115200))
            link.reset_input_buffer()
            link.write(b"?")
            sent += b"?"
            got += read_n(link, 3)
            link.write(b"S")
            sent += b"S"
            got += read_n(link, 160)
            link.write(b"s")
            sent += b"s"
            assert link.set_rts(True) is False  # a pty has no modem lines
            link.close()
            # the record on the wire when streaming stopped has left the server
            assert wait_until(lambda n=passes: _drained(srv, n))
        assert recorder.links_opened == 2
    reader = open_capture(path)
    assert reader.header.device_model == "tiny"
    records = reader.records()
    data = [r for r in records if r.type is RecordType.SERIAL]
    assert b"".join(r.payload for r in data if r.direction is H2D) == bytes(sent)
    assert b"".join(r.payload for r in data if r.direction is D2H) == bytes(got)
    events = [r.event()["event"] for r in records if r.type is RecordType.EVENT]
    assert events == ["open", "reset_input_buffer", "rts", "close"] * 2
    rts = [r.event() for r in records if r.type is RecordType.EVENT][2]
    assert rts == {"event": "rts", "level": True, "supported": False}
    # A command precedes its reply, and host times grow with file order per direction.
    first_cmd = next(i for i, r in enumerate(data) if r.direction is H2D)
    first_reply = next(i for i, r in enumerate(data) if r.direction is D2H)
    assert first_cmd < first_reply
    for direction in (H2D, D2H):
        times = [r.t_ns for r in data if r.direction is direction]
        assert times == sorted(times) and times[0] >= 0


class FakeHidDevice:
    """The methods HidLink uses, like cython-hidapi's ``hid.device``."""

    def __init__(self) -> None:
        self.written: list[bytes] = []
        self.features: list[bytes] = []
        self.reports = [bytes([i]) * 52 for i in range(5)]

    def open(self, vid, pid, serial=None):
        self.opened = (vid, pid)

    def read(self, size, timeout_ms=0):
        return list(self.reports.pop(0)) if self.reports else []

    def write(self, data):
        self.written.append(bytes(data))
        return len(data)

    def send_feature_report(self, data):
        self.features.append(bytes(data))
        return len(data)

    def get_feature_report(self, report_id, size):
        return [report_id] + [0xAB] * (size - 1)

    def close(self):
        pass


class FakeHid:
    def __init__(self) -> None:
        self.dev = FakeHidDevice()

    def device(self):
        return self.dev


def test_hid_reports_are_recorded_with_kind(tmp_path):
    path = tmp_path / "hydra.mcr.gz"
    header = CaptureHeader.new("hydra", "hid", {"vendor_id": 0x1532})
    with recording_wrapper(path, header) as recorder:
        link = recorder(HidLink(0x1532, 0x0300, hid_module=FakeHid()))
        link.send_feature_report(bytes([0, 7, 1]))
        assert link.get_feature_report(0, 8) == bytes([0] + [0xAB] * 7)
        link.write(b"\x00\x42")
        reports = [link.read(64, 10) for _ in range(6)]
        link.close()
    assert reports[-1] == b"" and reports[0] == bytes(52)
    records = [r for r in open_capture(path) if r.type is RecordType.HID]
    assert [(r.direction, r.kind) for r in records[:4]] == [
        (H2D, HidKind.FEATURE_SEND), (H2D, HidKind.FEATURE_GET), (D2H, HidKind.FEATURE_GET),
        (H2D, HidKind.OUTPUT)]
    assert records[1].feature_request() == (0, 8)
    assert records[2].payload == bytes([0] + [0xAB] * 7)
    inputs = [r.payload for r in records if r.kind is HidKind.INPUT]
    assert inputs == [bytes([i]) * 52 for i in range(5)]  # empty reads are not records


def test_can_frames_are_logged_with_direction(tmp_path):
    path = tmp_path / "xsens.log"
    header = CaptureHeader.new("xsens-can", "can", {"bitrate": 500000}, sensor_count=1)
    channel = f"rec-{time.monotonic_ns()}"
    device_bus = can.Bus(interface="virtual", channel=channel)
    try:
        with recording_wrapper(path, header) as recorder:
            link = recorder(CanLink("virtual", channel))
            link.send(can.Message(arbitration_id=0x7E0, data=b"\x01\x02", is_extended_id=False))
            request = device_bus.recv(1.0)
            assert request is not None and request.arbitration_id == 0x7E0
            for i in range(3):
                device_bus.send(can.Message(arbitration_id=0x21, data=bytes([i] * 8),
                                            is_extended_id=False))
            replies = [link.recv(1.0) for _ in range(3)]
            link.close()
    finally:
        device_bus.shutdown()
    assert all(m is not None for m in replies)
    reader = open_can_capture(path)
    assert reader.header.device_model == "xsens-can"
    assert reader.header.settings == {"bitrate": 500000}
    records = reader.records()
    assert [(r.direction, r.message.arbitration_id) for r in records] == [
        (H2D, 0x7E0), (D2H, 0x21), (D2H, 0x21), (D2H, 0x21)]
    assert [bytes(r.message.data) for r in records[1:]] == [bytes([i] * 8) for i in range(3)]
    assert [r.message.is_rx for r in records] == [False, True, True, True]
    times = [r.t for r in records]
    assert times == sorted(times) and 0 <= times[0] < 5


def test_recording_failure_never_breaks_the_link(tmp_path, caplog):
    path = tmp_path / "tiny.mcr"
    with PtySerialServer(TinyDevice()) as srv:
        recorder = recording_wrapper(path, CaptureHeader.new("tiny", "serial", {}))
        link = recorder(SerialLink(srv.path, 115200))
        recorder.close()  # e.g. the capture was closed before the device stopped
        link.write(b"?")
        assert read_n(link, 3) == b"OK\r"
        link.close()
    # the write and every read that returned bytes (the reply may come in pieces on a
    # loaded machine) failed to record, each counted
    assert link.record_errors >= 2
    assert "traffic no longer recorded" in caplog.text


def test_link_kind_must_match_the_capture(tmp_path):
    with PtySerialServer(TinyDevice()) as srv, recording_wrapper(
            tmp_path / "x.log", CaptureHeader.new("xsens-can", "can", {})) as recorder:
        serial_link = SerialLink(srv.path, 115200)
        try:
            with pytest.raises(ValueError, match="records can traffic, not a serial link"):
                recorder(serial_link)
        finally:
            serial_link.close()


def test_a_can_capture_refuses_an_existing_sidecar(tmp_path):
    from mocapd.drivers.capture.can_log import CanCaptureWriter

    path = tmp_path / "bus.log"
    (tmp_path / "bus.log.json").write_text("mine\n")
    header = CaptureHeader.new("xsens-can", "can", {})
    with pytest.raises(FileExistsError, match=r"bus\.log\.json exists"):
        CanCaptureWriter(path, header)
    with pytest.raises(FileExistsError, match=r"bus\.log\.json exists"):
        recording_wrapper(path, header)
    assert (tmp_path / "bus.log.json").read_text() == "mine\n" and not path.exists()


@pytest.mark.parametrize(("name", "transport", "partial"), [
    ("take.mcr.gz", "serial", ["take.partial.mcr.gz"]),
    ("hydra.mcr", "hid", ["hydra.partial.mcr"]),
    ("bus.asc", "can", ["bus.partial.asc", "bus.partial.asc.json"]),
])
def test_overwrite_records_beside_the_old_capture_until_finish(tmp_path, name, transport,
                                                               partial):
    from mocapd.drivers.capture.can_log import sidecar_path

    path = tmp_path / name
    old = [path] + ([sidecar_path(path)] if transport == "can" else [])
    for file in old:
        file.write_text("mine\n")
    model = {"serial": "tiny", "hid": "hydra", "can": "xsens-can"}[transport]
    for keep in (False, True):
        recorder = recording_wrapper(path, CaptureHeader.new(model, transport, {}),
                                     overwrite=True)
        assert recorder.replaces == path and Path(recorder.path).name == partial[0]
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
            [f.name for f in old] + partial)
        recorder.finish(keep=keep)
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f.name for f in old)
        mine = [f.read_bytes() == b"mine\n" for f in old]
        assert all(mine) if not keep else not any(mine)
    if transport == "can":
        assert open_can_capture(path).header.device_model == model
    else:
        assert open_capture(path).header.device_model == model


def test_a_new_capture_is_written_in_place(tmp_path):
    path = tmp_path / "take.mcr"
    recorder = recording_wrapper(path, CaptureHeader.new("tiny", "serial", {}))
    assert recorder.replaces is None and Path(recorder.path) == path
    recorder.finish(keep=False)  # nothing to keep the old one of: the file stays
    assert open_capture(path).header.device_model == "tiny"
