"""A stop ends a device's reader thread at once in every state, on a real pty simulator.

No wall-clock figure is asserted (``benchmarks/bench_shutdown.py`` measures them): each
state is made to wait far longer than the test's deadline (a handshake timeout of 30 s,
a back-off of 30 s), so a stop that ends before that deadline was ended by the stop
event, not by the wait running out.
"""

from __future__ import annotations

import threading
import time

import pytest
from support import wait_until

from mocapd.drivers.capture.format import Direction
from mocapd.drivers.device import Device, DeviceState
from mocapd.drivers.flock.driver import SHORT_WAITS, FlockDriver
from mocapd.simulators.faults import FaultInjector
from mocapd.simulators.flock import FlockSimulator

LONG = 30.0  # every wait the device is stopped in
DEADLINE = 10.0  # well below LONG: the stop, not the wait's end, ended it


def _silent_sim() -> tuple[FlockSimulator, bytearray]:
    """A flock that takes commands but whose every answer is lost (a stall longer than
    the test), and the bytes the host sent it."""
    faults = FaultInjector()
    faults.stall(3600.0, at=time.monotonic())
    sent = bytearray()

    def tap(direction: Direction, data: bytes, ns: int) -> None:
        if direction == Direction.HOST_TO_DEVICE:
            sent.extend(data)

    return FlockSimulator(birds=1, autoconfig_s=0.05, faults=faults, tap=tap).start(), sent


def _device(port: str, settings: dict, **kwargs) -> Device:
    driver = FlockDriver("flock", {**SHORT_WAITS, **settings})
    return Device(driver, {"port": port}, lambda frame: None, **kwargs)


def _stop_ends_it(device: Device) -> None:
    """``stop`` returns (from another thread), the thread is gone, state stopped, all
    before DEADLINE."""
    done = threading.Event()
    result: list[bool] = []

    def stop() -> None:
        result.append(device.stop(timeout=LONG))
        done.set()

    threading.Thread(target=stop, daemon=True).start()
    assert done.wait(DEADLINE), "stop did not return before the deadline"
    assert result == [True]
    assert device.state == DeviceState.STOPPED


@pytest.mark.parametrize(("wait", "last_command"), [
    ("point_wait_s", b"\x42"),  # POINT, then the settle wait
    ("autoconfig_wait_s", b"\x50\x32\x02"),  # auto-configuration of two units
    ("reply_timeout_s", b"\x4f\x00"),  # EXAMINE bird status, then its reply's wait
])
def test_stop_during_a_handshake_wait_of_a_device_that_never_answers(wait, last_command):
    sim, sent = _silent_sim()
    settings = {wait: LONG}
    if wait == "autoconfig_wait_s":
        settings["units"] = 2  # the master auto-configures a flock of two units
    try:
        device = _device(sim.path, settings)
        device.start()
        # In the long wait: its command was sent, and nothing after it.
        assert wait_until(lambda: bytes(sent).endswith(last_command), DEADLINE), sent
        assert device.state == DeviceState.INITIALISING
        _stop_ends_it(device)
        assert device.stats().faults.get("device_error", 0) == 0  # not a timed-out reply
    finally:
        sim.stop()


def test_stop_while_streaming_puts_the_flock_to_rest():
    sim = FlockSimulator(birds=1, autoconfig_s=0.05).start()
    frames: list[object] = []
    try:
        driver = FlockDriver("flock", dict(SHORT_WAITS))
        device = Device(driver, {"port": sim.path}, frames.append)
        device.start()
        assert wait_until(lambda: len(frames) >= 5, 60.0), device.stats()
        _stop_ends_it(device)
        assert wait_until(lambda: not sim.device.streaming, DEADLINE)  # POINT, SLEEP sent
    finally:
        sim.stop()


def test_stop_in_the_back_off_after_a_watchdog():
    """A device that stops answering while streaming: the watchdog fires, the short
    resume probes find nobody, the long back-off begins; a stop ends each of them."""
    faults = FaultInjector()
    sim = FlockSimulator(birds=1, autoconfig_s=0.05, faults=faults).start()
    frames: list[object] = []
    try:
        driver = FlockDriver("flock", dict(SHORT_WAITS))
        device = Device(driver, {"port": sim.path}, frames.append, watchdog_s=0.2,
                        backoff=[LONG])
        device.start()
        assert wait_until(lambda: len(frames) >= 5, 60.0), device.stats()
        faults.stall(3600.0, at=time.monotonic())
        assert device.wait_for_state(DeviceState.RESETTING, DEADLINE)
        _stop_ends_it(device)
        assert device.stats().faults.get("watchdog") == 1
    finally:
        sim.stop()


def test_stop_while_waiting_for_an_unplugged_port(tmp_path):
    device = _device(str(tmp_path / "no-such-port"), {}, backoff=[LONG])
    device.start()
    assert device.wait_for_state(DeviceState.WAITING_FOR_PORT, DEADLINE)
    _stop_ends_it(device)


def test_stop_while_the_port_is_gone_after_an_unplug():
    sim = FlockSimulator(birds=1, autoconfig_s=0.05).start()
    frames: list[object] = []
    try:
        driver = FlockDriver("flock", dict(SHORT_WAITS))
        device = Device(driver, {"port": sim.path}, frames.append, backoff=[LONG])
        device.start()
        assert wait_until(lambda: len(frames) >= 5, 60.0), device.stats()
        sim.server.unplug()
        assert device.wait_for_state(DeviceState.WAITING_FOR_PORT, DEADLINE)
        _stop_ends_it(device)
    finally:
        sim.stop()


def test_an_outage_is_logged_once_when_it_begins_and_once_when_it_ends(caplog):
    """Many reconnect attempts while the port is gone: one warning, one info line when
    the device streams again, the attempts themselves at debug level only."""
    sim = FlockSimulator(birds=1, autoconfig_s=0.05).start()
    frames: list[object] = []
    try:
        driver = FlockDriver("flock", dict(SHORT_WAITS))
        device = Device(driver, {"port": sim.path}, frames.append, backoff=[0.02])
        device.start()
        assert wait_until(lambda: len(frames) >= 5, 60.0), device.stats()
        caplog.clear()
        caplog.set_level("DEBUG", logger="mocapd.drivers.device")
        sim.server.unplug()
        assert wait_until(lambda: device.stats().faults.get("open_failed", 0) >= 5, 60.0)
        count = len(frames)
        sim.server.replug()
        assert wait_until(lambda: len(frames) > count + 5, 60.0), device.stats()
        device.stop()
        ours = [r for r in caplog.records if r.name == "mocapd.drivers.device"]
        warnings = [r for r in ours if r.levelname == "WARNING"]
        infos = [r.getMessage() for r in ours if r.levelname == "INFO"]
        assert len(warnings) == 1, [r.getMessage() for r in warnings]
        again = [m for m in infos if "streaming again" in m]
        assert len(again) == 1 and "reconnect attempts" in again[0], infos
        attempts = int(again[0].split("; ")[-1].split()[0])
        assert attempts >= 5
        assert all("->" not in m for m in infos)  # state changes: debug only
        assert sum("->" in r.getMessage() for r in ours if r.levelname == "DEBUG") >= 10
    finally:
        sim.stop()
