"""The hid module double has the shape and error behaviour of cython-hidapi's ``hid``."""

from __future__ import annotations

import inspect
import threading
import time

import hid
import pytest
from support import wait_until

from mocapd.simulators.hid_double import HidDouble, device_info


class EchoDevice:
    """Reports queued by the test; feature reports stored."""

    def __init__(self, path=b"sim:0", vid=0x1234, pid=0x5678, serial="S1"):
        self.info = device_info(path, vid, pid, serial_number=serial, manufacturer="Acme",
                                product="Echo")
        self.reports: list[bytes] = []
        self.feature = b"\x00" + bytes(range(1, 20))
        self.written: list[bytes] = []
        self.cond = threading.Condition()
        #: reads that found no report and waited for one
        self.waiting_reads = 0

    def push(self, report: bytes) -> None:
        with self.cond:
            self.reports.append(report)
            self.cond.notify_all()

    def read_report(self, timeout_s, gone):
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self.cond:
            if not self.reports and not gone.is_set():
                self.waiting_reads += 1
            while not self.reports and not gone.is_set():
                left = 0.05 if deadline is None else deadline - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(min(left, 0.05))
            return self.reports.pop(0) if self.reports else None

    def write_report(self, data):
        self.written.append(data)
        return len(data)

    def set_feature(self, data):
        self.feature = data
        return len(data)

    def get_feature(self, report_id, max_length):
        return self.feature if report_id == self.feature[0] else None


PUBLIC = sorted(n for n in dir(hid.device) if not n.startswith("_"))


def test_same_methods_and_parameters_as_the_real_module():
    double = HidDouble()
    assert sorted(n for n in dir(double.device) if not n.startswith("_")) == PUBLIC
    for name in ("device", "enumerate", "version_str", "__version__"):
        assert hasattr(hid, name) and hasattr(double, name)
    assert isinstance(double.version_str(), str)
    for name in PUBLIC:
        real = inspect.signature(getattr(hid.device, name))
        mine = inspect.signature(getattr(double.device, name))
        assert [(p.name, p.default, p.kind) for p in real.parameters.values()] == [
            (p.name, p.default, p.kind) for p in mine.parameters.values()], name
    real_enum = inspect.signature(hid.enumerate)
    mine_enum = inspect.signature(double.enumerate)
    assert [(p.name, p.default) for p in real_enum.parameters.values()] == [
        (p.name, p.default) for p in mine_enum.parameters.values()]
    assert callable(double.device) and isinstance(double.device(), double.device)


@pytest.mark.parametrize("module_kind", ["real", "double"])
def test_not_open_and_open_failure_behave_alike(module_kind):
    module = hid if module_kind == "real" else HidDouble()
    dev = module.device()
    for call in (lambda: dev.read(8), lambda: dev.write([0, 1]),
                 lambda: dev.send_feature_report([0, 1]),
                 lambda: dev.get_feature_report(0, 8), lambda: dev.set_nonblocking(1),
                 lambda: dev.get_manufacturer_string(), lambda: dev.get_product_string(),
                 lambda: dev.get_serial_number_string(), lambda: dev.get_input_report(0, 8)):
        with pytest.raises(ValueError, match="not open"):
            call()
    with pytest.raises(OSError, match="open failed"):
        dev.open(0x1532, 0x0300)
    with pytest.raises(OSError, match="open failed"):
        dev.open_path(b"/no/such/hidraw")
    dev.close()
    dev.close()  # idempotent


def test_enumerate_open_read_write_features():
    double = HidDouble()
    echo = EchoDevice()
    double.attach(echo)
    double.attach(EchoDevice(path=b"sim:1", pid=0x9999, serial="S2"))
    assert [d["path"] for d in double.enumerate()] == [b"sim:0", b"sim:1"]
    assert [d["path"] for d in double.enumerate(0x1234, 0x5678)] == [b"sim:0"]
    real_keys = {"path", "vendor_id", "product_id", "serial_number", "release_number",
                 "manufacturer_string", "product_string", "usage_page", "usage",
                 "interface_number"}
    assert set(double.enumerate()[0]) == real_keys
    dev = double.device()
    dev.open(0x1234, 0x5678, "S1")
    assert dev.get_manufacturer_string() == "Acme"
    assert dev.get_product_string() == "Echo"
    assert dev.get_serial_number_string() == "S1"
    assert dev.read(64, 20) == []                     # timeout: empty list
    echo.push(bytes([1, 2, 3, 4]))
    got = dev.read(3, 100)
    assert got == [1, 2, 3] and all(isinstance(x, int) for x in got)
    assert dev.set_nonblocking(1) == 0
    assert dev.read(64) == []                          # non-blocking, nothing queued
    assert dev.write(b"\x00\x05") == 2 and echo.written == [b"\x00\x05"]
    assert dev.send_feature_report([0, 9, 9]) == 3
    assert dev.get_feature_report(0, 2) == [0, 9]
    with pytest.raises(OSError, match="read error"):
        dev.get_feature_report(7, 8)
    with pytest.raises(OSError, match="open failed"):
        double.device().open(0x1234, 0x5678, "nope")
    dev.close()


def test_blocking_read_wakes_on_report_and_unplug_replug():
    double = HidDouble()
    echo = EchoDevice()
    double.attach(echo)
    dev = double.device()
    dev.open_path(b"sim:0")
    threading.Timer(0.05, echo.push, args=(b"\x07",)).start()  # a report that comes later
    assert dev.read(8) == [7]                          # timeout_ms=0 blocks until a report
    results = []

    def reader():
        try:
            dev.read(8)
        except OSError as exc:
            results.append(str(exc))

    waited = echo.waiting_reads
    t = threading.Thread(target=reader)
    t.start()
    assert wait_until(lambda: echo.waiting_reads > waited)  # the read blocks...
    double.unplug(echo)  # ...until the cable is pulled
    t.join(30.0)
    assert results == ["read error"]
    assert dev.write(b"\x00") == -1                    # hidapi returns -1, no exception
    assert dev.send_feature_report(b"\x00") == -1
    with pytest.raises(OSError):
        dev.get_feature_report(0, 8)
    with pytest.raises(OSError):
        dev.get_serial_number_string()
    assert double.enumerate() == []
    with pytest.raises(OSError, match="open failed"):
        double.device().open(0x1234, 0x5678)
    double.replug(echo)
    with pytest.raises(OSError):
        dev.read(8, 10)                                # the old handle stays dead
    fresh = double.device()
    fresh.open(0x1234, 0x5678)
    echo.push(b"\x08")
    assert fresh.read(8, 200) == [8]
