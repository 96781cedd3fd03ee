"""Streaming serial ports read by the daemon loop itself (hosted streams), in process.

Two simulated Flocks on real ptys: while they stream the loop reads their ports (no
thread hand-off); a device unplugged goes back to its own thread for the reset while the
other keeps streaming through the loop; a stop ends everything. A hosted port is read
once or twice per frame (its VMIN), and goes back to its thread as it was.
"""

from __future__ import annotations

import math
import os
import select
import sys
import termios
import textwrap
import tty
from pathlib import Path

import numpy as np
import pytest
from support import wait_until

from mocapd.daemon.config import load_config
from mocapd.daemon.frames import FrameHandover
from mocapd.daemon.service import Service
from mocapd.drivers import device as device_module
from mocapd.drivers.device import WAKE_AHEAD_S, Device, DeviceState, HostedStream
from mocapd.drivers.flock.driver import FlockDriver
from mocapd.drivers.flock.words import pack_words
from mocapd.drivers.frame import SensorFrame
from mocapd.drivers.transports import open_link
from mocapd.simulators.flock import FlockSimulator

BIRDS = 4


def _rig(tmp: Path, ports: dict[str, str]) -> Path:
    devices = "".join(textwrap.dedent(f"""
        [[devices]]
        name = "{name}"
        model = "flock"
        watchdog = 0.5
        backoff = [0.2]
        [devices.link]
        port = "{port}"
        [devices.settings]
        birds = {BIRDS}
        point_wait_s = 0.05
        autoconfig_wait_s = 0.15
        status_wait_s = 0.05
        command_wait_s = 0.0
        """) for name, port in ports.items())
    rig = tmp / "rig.toml"
    rig.write_text(textwrap.dedent(f"""
        [daemon]
        control = "ipc://{tmp}/control"
        publish = "ipc://{tmp}/publish"
        rate = 30.0
        """) + devices, encoding="utf-8")
    return rig


@pytest.fixture
def two_flocks(tmp_path):
    sims = {name: FlockSimulator(birds=BIRDS, autoconfig_s=0.05).start() for name in "ab"}
    service = Service(load_config(_rig(tmp_path, {n: s.path for n, s in sims.items()})))
    try:
        service.start()
        yield service, sims
    finally:
        service.stop()
        for sim in sims.values():
            sim.stop()


def _received(service: Service, name: str) -> int:
    return service.handover.received.get(name, 0)


def test_streaming_ports_are_read_by_the_loop(two_flocks):
    service, _ = two_flocks
    assert wait_until(lambda: all(_received(service, n) > 20 for n in "ab"), 30.0)
    for name in "ab":
        device = service.devices[name]
        assert device.state == DeviceState.STREAMING
        assert device.hosted_streams == 1
        assert device.stats().frames >= _received(service, name) > 20
    assert service.handover.total_dropped() == 0


def _voluntary_switches(native_id: int) -> int:
    with open(f"/proc/self/task/{native_id}/status") as status:
        for line in status:
            if line.startswith("voluntary_ctxt_switches:"):
                return int(line.split()[1])
    raise AssertionError("no voluntary_ctxt_switches")


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(),
                    reason="counts context switches in Linux's /proc")
def test_a_device_thread_sleeps_while_the_loop_reads_its_port(two_flocks):
    # Woken by the port coming back or by the device's stop only (it woke 20 times a
    # second before, to look at the stop): none while 60 frames stream through the loop.
    service, _ = two_flocks
    assert wait_until(lambda: all(service.devices[n].hosted_streams == 1 for n in "ab"), 30.0)
    threads = {n: service.devices[n]._thread.native_id for n in "ab"}
    before = {n: _voluntary_switches(t) for n, t in threads.items()}
    first = _received(service, "a")
    assert wait_until(lambda: _received(service, "a") > first + 60, 30.0)
    for name, thread in threads.items():
        if service.devices[name].hosted_streams == 1:  # (not handed back meanwhile)
            assert _voluntary_switches(thread) - before[name] <= 2, name
    service.stop()  # and the stop still wakes them at once
    assert all(service.devices[n].state == DeviceState.STOPPED for n in "ab")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux's thread names")
def test_the_daemon_threads_carry_their_names_for_the_system(two_flocks):
    # top -H and ps -L tell the loop and each device's reader thread apart
    service, _ = two_flocks
    assert wait_until(lambda: all(service.devices[n].hosted_streams == 1 for n in "ab"), 30.0)

    def comm(thread) -> str:
        return Path(f"/proc/self/task/{thread.native_id}/comm").read_text().strip()

    assert comm(service._thread) == "mocapd-loop"
    assert comm(service.devices["a"]._thread) == "dev:a"
    assert comm(service.devices["b"]._thread) == "dev:b"


def test_an_unplugged_port_goes_back_to_its_thread_and_the_other_streams_on(two_flocks):
    service, sims = two_flocks
    assert wait_until(lambda: all(service.devices[n].hosted_streams == 1
                                  and _received(service, n) > 10 for n in "ab"), 30.0)
    sims["a"].server.unplug()
    assert wait_until(lambda: service.devices["a"].state != DeviceState.STREAMING, 10.0)
    # while a's thread waits for its port, b's frames keep reaching the loop
    before = _received(service, "b")
    assert wait_until(lambda: _received(service, "b") > before + 30, 10.0)
    assert service.devices["a"].state in (DeviceState.WAITING_FOR_PORT,
                                          DeviceState.RESETTING, DeviceState.OPENING,
                                          DeviceState.INITIALISING)
    assert service.devices["b"].hosted_streams == 1
    sims["a"].server.replug()
    # a streams again, read by the loop again (a second hosted session)
    assert wait_until(lambda: service.devices["a"].hosted_streams == 2
                      and service.devices["a"].state == DeviceState.STREAMING, 30.0)
    again = _received(service, "a")
    assert wait_until(lambda: _received(service, "a") > again + 10, 10.0)
    faults = service.devices["a"].stats().faults
    assert faults.get("link_lost", 0) + faults.get("watchdog", 0) >= 1


def test_a_stop_ends_hosted_devices(two_flocks):
    service, _ = two_flocks
    assert wait_until(lambda: all(service.devices[n].hosted_streams == 1 for n in "ab"), 30.0)
    service.stop()
    for name in "ab":
        assert service.devices[name].state == DeviceState.STOPPED


def test_handover_hosts_only_while_a_loop_hosts():
    handover = FrameHandover()
    try:
        stream = object()
        assert not handover.host(stream)  # no loop: the device thread reads itself
        handover.start_hosting()
        assert handover.host(stream)
        assert handover.stop_hosting() == [stream]  # offered, never taken: given back
        assert not handover.host(stream)
        handover.start_hosting()
        assert handover.host(stream)
        assert handover.take().hosted == [stream]
        assert handover.take().hosted == []
    finally:
        handover.close()


def test_frames_put_by_the_hosting_thread_do_not_wake_it():
    handover = FrameHandover()
    try:
        handover.start_hosting()
        frame = SensorFrame(device="d", sequence=0, position=np.zeros((1, 3)),
                            orientation=np.tile([1.0, 0, 0, 0], (1, 1)),
                            valid=np.ones(1, bool), received_ns=1)
        handover.put(frame)
        assert not select.select([handover.fd], [], [], 0)[0]
        assert handover.take().frames["d"] == [frame]
    finally:
        handover.close()


def _flock_frame(birds: int, x: int) -> bytes:
    """One group-mode frame of position/quaternion records (identity), birds 1..birds."""
    words = np.array([x, 0, 0, 32764, 0, 0, 0], dtype=np.int16)
    record = pack_words(words[None])[0].tobytes()
    return b"".join(record + bytes([a]) for a in range(1, birds + 1))


@pytest.mark.parametrize("kernel_bytes", [True, False], ids=["one-ioctl", "tcsetattr"])
def test_a_hosted_port_is_read_once_or_twice_per_frame(tmp_path, monkeypatch, kernel_bytes):
    # A 12-bird frame (180 bytes) trickles in over 15.6 ms: the port reports readable
    # only once the frame's bytes are in but the last 3 ms of them (its VMIN; a read that
    # frames what is there), then once the rest is in: two reads per frame, not one per
    # chunk. The reader thread gets the port back as it was. (The host rearms the port,
    # sets its VMIN, after each read, once it handled the read's frames.) The VMIN is
    # written by one TCSETS of the kernel's termios bytes on Linux, by tcsetattr where
    # their layout is not the one checked: the port's settings but VMIN stay as they were.
    if not kernel_bytes:
        monkeypatch.setattr(device_module, "_kernel_termios", lambda fd, attrs: None)
    master, slave = os.openpty()
    tty.setraw(slave)
    link = open_link("serial", {"port": os.ttyname(slave)})
    got: list[SensorFrame] = []
    device = Device(FlockDriver("f", {"birds": 12}), {"port": os.ttyname(slave)}, got.append)
    stream = HostedStream(device, link, link.fileno())
    ahead = math.ceil(115200 / 10 * WAKE_AHEAD_S)  # bytes of the line's 3 ms
    assert ahead == 35
    waiting = select.poll()
    waiting.register(stream.fd, select.POLLIN)
    settings = termios.tcgetattr(stream.fd)

    def vmin() -> int:
        now = termios.tcgetattr(stream.fd)
        assert now[:6] == settings[:6]
        assert [c for k, c in enumerate(now[6]) if k != termios.VMIN] == \
            [c for k, c in enumerate(settings[6]) if k != termios.VMIN]
        return now[6][termios.VMIN]

    def arrived(n: int) -> bool:
        return link._serial.in_waiting == n

    try:
        first, second = _flock_frame(12, 400), _flock_frame(12, 800)
        os.write(master, first[:20])
        assert wait_until(lambda: waiting.poll(0), 10.0)  # nothing asked yet: any byte
        assert stream.on_readable() and got == []
        assert vmin() == 0  # the VMIN is the rearm's
        stream.rearm()
        assert vmin() == 160 - ahead  # what the frame still needs, but its last 3 ms
        if sys.platform.startswith("linux"):
            assert (stream._raw is not None) == kernel_bytes
        os.write(master, first[20:144])
        assert wait_until(lambda: arrived(124), 10.0)
        assert waiting.poll(0) == []  # 124 of 125 bytes: no wake-up
        os.write(master, first[144:150])
        assert wait_until(lambda: waiting.poll(0), 10.0)
        assert stream.on_readable() and got == [] and not stream.fresh
        stream.rearm()
        assert vmin() == 30  # the frame's last two records
        os.write(master, first[150:170])
        assert wait_until(lambda: arrived(20), 10.0)
        assert waiting.poll(0) == []
        os.write(master, first[170:] + second[:7])
        assert wait_until(lambda: waiting.poll(0), 10.0)
        assert stream.on_readable() and stream.fresh
        assert vmin() == 30  # the frame's posture before the tcsetattr
        stream.rearm()
        assert len(got) == 1 and got[0].valid.all()  # the rest in one read
        assert link._serial.in_waiting == 0
        assert vmin() == 173 - ahead  # the next frame's 7 bytes are in
        os.write(master, second[7:])  # all at once: one read takes it
        assert wait_until(lambda: waiting.poll(0), 10.0)
        assert stream.on_readable() and len(got) == 2 and stream.reads == 4
        stream.finish()
        assert vmin() == 0  # as pyserial set it: the reader thread reads chunk by chunk
        os.write(master, first[:5])
        assert wait_until(lambda: waiting.poll(0), 10.0)
    finally:
        link.close()
        os.close(master)
        os.close(slave)
