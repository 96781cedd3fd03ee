"""Links over a real pseudo-terminal, python-can's virtual bus and a hidapi double."""

from __future__ import annotations

import contextlib
import os
import threading
import time
import tty
from importlib.metadata import EntryPoint, entry_points
from typing import ClassVar

import can
import pytest
from support import wait_until

from mocapd.drivers.transports import (
    ByteLink,
    LinkClosed,
    LinkLost,
    LinkSettingsError,
    MessageLink,
    PortBusy,
    PortNotFound,
    PortPermissionDenied,
    ReportLink,
    kinds,
    link_class,
    link_kinds,
    open_link,
)
from mocapd.drivers.transports.hid_link import HidLink
from mocapd.drivers.transports.serial_link import SerialLink


@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    path = os.ttyname(slave)
    state = {"master": master}
    yield path, state
    for fd in (state["master"], slave):
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)


# -- serial ------------------------------------------------------------------------------


def test_serial_bytes_both_ways_over_pty(pty_pair):
    path, state = pty_pair
    with open_link("serial", {"port": path, "baudrate": 115200}) as link:
        assert isinstance(link, SerialLink)
        os.write(state["master"], b"\x80\x01record")
        data = link.read(64, 1.0)
        assert data == b"\x80\x01record"
        assert abs(time.monotonic_ns() - link.received_ns) < 1e9
        link.write(b"B\x47")
        assert os.read(state["master"], 16) == b"B\x47"


def test_serial_read_returns_on_first_data_not_after_timeout(pty_pair):
    path, state = pty_pair
    with SerialLink(path) as link:
        threading.Timer(0.05, os.write, (state["master"], b"abc")).start()
        t0 = time.monotonic()
        data = link.read(4096, 60.0)
        elapsed = time.monotonic() - t0
        assert data.startswith(b"a")
        assert elapsed < 30.0  # with the data, long before its timeout
        # Nothing more: the read waits its timeout and returns empty.
        rest = data[1:] + link.read(4096, 0.05)
        assert rest == b"bc"
        t0 = time.monotonic()
        assert link.read(10, 0.1) == b""
        assert 0.08 < time.monotonic() - t0 < 30.0  # its timeout (later when loaded)


def test_serial_read_limits_to_size(pty_pair):
    path, state = pty_pair
    with SerialLink(path) as link:
        os.write(state["master"], b"0123456789")
        first = link.read(4, 30.0)
        assert 1 <= len(first) <= 4  # never more than asked for
        got = first
        while len(got) < 10:
            chunk = link.read(100, 30.0)
            assert chunk, got
            got += chunk
        assert got == b"0123456789"


def test_set_rts_on_pty_returns_false_without_raising(pty_pair, caplog):
    path, _ = pty_pair
    with SerialLink(path) as link, caplog.at_level("DEBUG"):
        assert link.set_rts(True) is False
        assert link.set_rts(False) is False
    assert sum("no RTS line" in r.getMessage() for r in caplog.records) == 1


def test_set_rts_on_loop_url_is_supported():
    with open_link("serial", {"port": "loop://"}) as link:
        assert link.set_rts(True) is True
        link.write(b"xyz")
        assert link.read(10, 0.5) == b"xyz"


def test_master_closed_raises_link_lost(pty_pair):
    path, state = pty_pair
    link = SerialLink(path)
    os.close(state["master"])
    state["master"] = None
    with pytest.raises(LinkLost) as err:
        link.read(10, 0.5)
    assert path in str(err.value)
    link.close()


def test_missing_path_is_a_clear_port_not_found(tmp_path):
    missing = str(tmp_path / "ttyUSB7")
    with pytest.raises(PortNotFound) as err:
        open_link("serial", {"port": missing})
    text = str(err.value)
    assert missing in text and "No such file or directory" in text


def test_second_open_is_busy(pty_pair):
    path, _ = pty_pair
    with SerialLink(path), pytest.raises(PortBusy) as err:
        SerialLink(path)
    assert "busy" in str(err.value)


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores file permissions")
def test_permission_denied(tmp_path):
    node = tmp_path / "ttyS9"
    node.write_bytes(b"")
    node.chmod(0)
    with pytest.raises(PortPermissionDenied) as err:
        SerialLink(str(node))
    assert "dialout" in str(err.value)


def test_closed_serial_link_raises_link_closed(pty_pair):
    path, _ = pty_pair
    link = SerialLink(path)
    link.close()
    link.close()  # idempotent
    with pytest.raises(LinkClosed):
        link.read(1, 0.01)
    with pytest.raises(LinkClosed):
        link.write(b"x")


def _nonwaiting_reads(path: str, master: int, direct: bool) -> list[object]:
    """What reads that do not wait give on a pty, through ``os.read`` (``direct``) or
    pyserial: nothing, bytes, all that is in (up to the size), then after a cancel, a
    close and the pty's hang-up."""
    seen: list[object] = []

    def read(link: SerialLink, size: int) -> None:
        try:
            seen.append(link.read(size, 0.0))
        except LinkClosed as exc:
            seen.append(("closed", str(exc).replace(path, "PORT")))
        except LinkLost as exc:
            seen.append(("lost", str(exc).replace(path, "PORT")))

    with SerialLink(path) as link:
        assert link._direct  # pyserial's POSIX port: the direct read is taken
        link._direct = direct
        read(link, 10)
        os.write(master, b"0123456789abcdef")
        assert wait_until(lambda: link._serial.in_waiting == 16)
        read(link, 4)
        read(link, 4096)
        assert link.received_ns
        read(link, 4096)
        os.close(master)
        read(link, 4096)  # hung up
        link.cancel()
        read(link, 1)
    read(link, 1)  # closed
    return seen


def test_a_read_without_waiting_is_the_same_direct_or_through_pyserial():
    results = []
    for direct in (False, True):
        master, slave = os.openpty()
        tty.setraw(slave)
        try:
            results.append(_nonwaiting_reads(os.ttyname(slave), master, direct))
        finally:
            os.close(slave)
    assert results[0] == results[1]
    assert results[1][:4] == [b"", b"0123", b"456789abcdef", b""]
    assert results[1][4][0] == "lost"


def test_a_read_without_waiting_of_a_url_port_goes_through_pyserial():
    with open_link("serial", {"port": "loop://"}) as link:
        assert not link._direct
        link.write(b"xyz")
        assert wait_until(lambda: link._serial.in_waiting == 3)
        assert link.read(10, 0.0) == b"xyz"


def test_cancel_aborts_a_blocking_read(pty_pair):
    path, _ = pty_pair
    with SerialLink(path) as link:
        threading.Timer(0.05, link.cancel).start()
        t0 = time.monotonic()
        with pytest.raises(LinkClosed):
            link.read(10, 3.0)
        assert time.monotonic() - t0 < 1.0


def test_the_registry_lists_the_shipped_link_kinds():
    assert {"serial", "can", "hid"} <= set(link_kinds())
    assert link_class("serial") is SerialLink and link_class("hid") is HidLink


def test_an_unknown_link_kind_is_one_line_naming_the_known_ones():
    with pytest.raises(LinkSettingsError) as info:
        open_link("usb-bulk", {})
    text = str(info.value)
    assert "\n" not in text and "'usb-bulk'" in text
    assert "known: can, hid, serial" in text


def test_a_link_kind_is_a_plugin(monkeypatch):
    """A package adds a kind by declaring an entry point; no edit of the transports."""
    shipped = list(entry_points(group=kinds.LINK_GROUP))
    plugin = EntryPoint(name="loopback", group=kinds.LINK_GROUP,
                        value="mocapd.drivers.transports.serial_link:SerialLink")
    monkeypatch.setattr(kinds, "entry_points", lambda group: [*shipped, plugin])
    kinds.refresh()
    try:
        assert "loopback" in link_kinds()
        with open_link("loopback", {"port": "loop://"}) as link:
            link.write(b"x")
            assert link.read(1, 1.0) == b"x"
    finally:
        monkeypatch.undo()
        kinds.refresh()
    assert "loopback" not in link_kinds()


def test_each_link_has_the_methods_its_protocol_types(fake_hid):
    with open_link("serial", {"port": "loop://"}) as serial_link:
        assert isinstance(serial_link, ByteLink)
    with open_link("can", {"interface": "virtual", "channel": "mocapd-proto"}) as can_link:
        assert isinstance(can_link, MessageLink)
    with open_link("hid", {"vendor_id": 0x1532, "product_id": 0x0300,
                           "hid_module": fake_hid}) as hid_link:
        assert isinstance(hid_link, ReportLink)


def test_open_link_rejects_bad_keys():
    with pytest.raises(LinkSettingsError, match="bogus"):
        open_link("serial", {"port": "loop://", "bogus": 1})
    with pytest.raises(LinkSettingsError, match="port"):
        open_link("serial", {"baudrate": 9600})


# -- CAN ---------------------------------------------------------------------------------


def test_can_virtual_send_and_receive():
    a = open_link("can", {"interface": "virtual", "channel": "mocapd-test-1",
                          "bitrate": 1_000_000})
    b = open_link("can", {"interface": "virtual", "channel": "mocapd-test-1"})
    try:
        msg = can.Message(arbitration_id=0x21, data=bytes([0x76, 0x41, 0, 0]),
                          is_extended_id=False)
        a.send(msg)
        got = b.recv(1.0)
        assert got is not None
        assert got.arbitration_id == 0x21 and bytes(got.data) == msg.data
        assert b.received_ns > 0
        t0 = time.monotonic()
        assert b.recv(0.05) is None
        assert time.monotonic() - t0 < 0.5
    finally:
        a.close()
        b.close()
    with pytest.raises(LinkClosed):
        b.recv(0.01)


def test_can_errors_are_link_errors(tmp_path):
    with pytest.raises(LinkSettingsError, match="not available"):
        open_link("can", {"interface": "no-such-interface", "channel": "x"})
    missing = str(tmp_path / "ttyACM3")
    with pytest.raises(PortNotFound) as err:
        open_link("can", {"interface": "slcan", "channel": missing, "sleep_after_open": 0})
    assert missing in str(err.value)


def test_can_recv_error_becomes_link_lost():
    class FailingBus:
        def __init__(self, **kwargs):
            pass

        def recv(self, timeout):
            raise can.CanOperationError("adapter unplugged")

        def shutdown(self):
            pass

    link = open_link("can", {"interface": "slcan", "channel": "x", "bus_factory": FailingBus})
    with pytest.raises(LinkLost, match="adapter unplugged"):
        link.recv(0.1)
    link.close()


# -- HID ---------------------------------------------------------------------------------


class FakeHidDevice:
    """The methods and error behaviour of cython-hidapi's ``hid.device``."""

    present: ClassVar[dict[tuple[int, int], bytes]] = {}
    unplugged = False

    def __init__(self):
        self._open = False
        self.written: list[bytes] = []
        self.reports: list[list[int]] = []
        self.features: list[bytes] = []

    def open(self, vendor_id=0, product_id=0, serial_number=None):
        if (vendor_id, product_id) not in self.present:
            raise OSError("open failed")
        self._open = True

    def open_path(self, path):
        if not isinstance(path, bytes):
            raise TypeError("path must be bytes")
        if path not in self.present.values():
            raise OSError("open failed")
        self._open = True

    def _check(self):
        if not self._open:
            raise ValueError("not open")

    def read(self, max_length, timeout_ms=0):
        self._check()
        if type(self).unplugged:
            raise OSError("read error")
        if self.reports:
            return self.reports.pop(0)[:max_length]
        time.sleep(timeout_ms / 1000)
        return []

    def write(self, buff):
        self._check()
        if type(self).unplugged:
            return -1
        self.written.append(bytes(buff))
        return len(buff)

    def send_feature_report(self, buff):
        self._check()
        if type(self).unplugged:
            return -1
        self.features.append(bytes(buff))
        return len(buff)

    def get_feature_report(self, report_num, max_length):
        self._check()
        if type(self).unplugged:
            raise OSError("read error")
        return [report_num] + [0xAB] * (max_length - 1)

    def set_nonblocking(self, v):
        self._check()
        return 0

    def get_manufacturer_string(self):
        self._check()
        return "Razer"

    def get_product_string(self):
        self._check()
        return "Razer Hydra"

    def get_serial_number_string(self):
        self._check()
        raise OSError("get serial number string error")

    def close(self):
        self._open = False


class FakeHidModule:
    device = FakeHidDevice


@pytest.fixture
def fake_hid():
    FakeHidDevice.present = {(0x1532, 0x0300): b"/dev/hidraw3"}
    FakeHidDevice.unplugged = False
    return FakeHidModule


def test_hid_open_by_ids_read_write_features(fake_hid):
    link = open_link("hid", {"vendor_id": 0x1532, "product_id": 0x0300,
                             "hid_module": fake_hid})
    assert isinstance(link, HidLink)
    link._dev.reports.append(list(range(52)))
    data = link.read(64, 100)
    assert data == bytes(range(52)) and isinstance(data, bytes)
    assert link.read(64, 10) == b""
    link.write(b"\x00\x01")
    assert link._dev.written == [b"\x00\x01"]
    link.send_feature_report(b"\x00" + bytes(90))
    assert link.get_feature_report(0, 4) == b"\x00\xab\xab\xab"
    assert link.strings() == {"manufacturer": "Razer", "product": "Razer Hydra",
                              "serial_number": None}
    link.close()
    with pytest.raises(LinkClosed):
        link.read(64, 10)


def test_hid_open_by_path(fake_hid):
    with HidLink(path="/dev/hidraw3", hid_module=fake_hid) as link:
        assert link.read(8, 1) == b""


def test_hid_open_failure_is_clear(fake_hid):
    with pytest.raises(PortNotFound) as err:
        HidLink(0x1532, 0x0301, hid_module=fake_hid)
    assert "1532:0301" in str(err.value)
    with pytest.raises(LinkSettingsError):
        HidLink(vendor_id=0x1532, hid_module=fake_hid)


def test_hid_unplug_is_link_lost(fake_hid):
    link = HidLink(0x1532, 0x0300, hid_module=fake_hid)
    FakeHidDevice.unplugged = True
    with pytest.raises(LinkLost, match="read error"):
        link.read(64, 10)
    with pytest.raises(LinkLost, match="returned -1"):
        link.write(b"\x00")
    with pytest.raises(LinkLost):
        link.send_feature_report(b"\x00")
    link.close()


def test_cancel_makes_can_and_hid_links_raise_closed(fake_hid):
    link = open_link("can", {"interface": "virtual", "channel": "mocapd-test-cancel"})
    threading.Timer(0.05, link.cancel).start()
    with pytest.raises(LinkClosed, match="cancelled"):
        link.recv(0.2)
    link.close()
    hid_link = HidLink(0x1532, 0x0300, hid_module=fake_hid)
    hid_link.cancel()
    with pytest.raises(LinkClosed, match="cancelled"):
        hid_link.read(64, 10)
    hid_link.close()


def test_socket_url_and_dropped_connection_is_link_lost():
    import socket

    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]
    try:
        link = open_link("serial", {"port": f"socket://127.0.0.1:{port}"})
        peer, _ = server.accept()
        peer.sendall(b"\x80abc")
        got = b""
        deadline = time.monotonic() + 2.0
        while len(got) < 4 and time.monotonic() < deadline:
            got += link.read(16, 0.5)  # a socket reports readiness, not a byte count
        assert got == b"\x80abc"
        link.write(b"B")
        assert peer.recv(4) == b"B"
        peer.close()
        with pytest.raises(LinkLost):
            for _ in range(20):  # the drop shows at the first read after it
                link.read(16, 0.1)
        link.close()
    finally:
        server.close()


@pytest.mark.parametrize(("code", "kind", "text"), [
    (2, PortNotFound, "no such port (No such file or directory)"),
    (13, PortPermissionDenied, "permission denied"),
    (16, PortBusy, "port busy"),
])
def test_os_errors_map_to_open_error_kinds(code, kind, text):
    from mocapd.drivers.transports import LinkOpenError, open_error

    err = open_error("/dev/ttyUSB0", code, "ignored when the errno is known")
    assert type(err) is kind and isinstance(err, LinkOpenError)
    assert str(err).startswith("/dev/ttyUSB0: ") and text in str(err)
    other = open_error("/dev/ttyUSB0", None, "Could not configure port")
    assert type(other) is LinkOpenError and "Could not configure port" in str(other)
