"""``mocapd run`` stops on SIGINT and SIGTERM at once, even in the middle of a device
handshake, and serves on IPv6 loopback.

The handshake is made to wait 30 s (a flock whose answers are all lost, with a 30 s
settle wait): a daemon that exits well before that was stopped by the signal, not by
the wait running out. ``benchmarks/bench_shutdown.py`` measures how fast.
"""

from __future__ import annotations

import signal
import socket
import time

import pytest
from support import wait_until
from support.run_daemon import RunningDaemon, flock_rig

from mocapd.protocol import Subscriber
from mocapd.simulators.faults import FaultInjector
from mocapd.simulators.flock import FlockSimulator

LONG = 30.0
DEADLINE = 15.0  # below LONG


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_run_exits_at_once_on_a_signal_during_a_handshake(tmp_path, signum):
    faults = FaultInjector()
    faults.stall(3600.0, at=time.monotonic())
    sim = FlockSimulator(birds=1, autoconfig_s=0.05, faults=faults).start()
    control = f"ipc://{tmp_path}/control"
    rig = flock_rig(tmp_path, sim.path, control, f"ipc://{tmp_path}/publish",
                    settings=f"point_wait_s = {LONG}")
    try:
        with RunningDaemon(rig, control) as daemon:
            daemon.wait_for_state("initialising")
            _, err = daemon.stop_by(signum, DEADLINE)
            assert daemon.process.returncode == 0, err
            assert "did not stop" not in err
    finally:
        sim.stop()


def _ipv6_loopback() -> bool:
    try:
        with socket.socket(socket.AF_INET6) as s:
            s.bind(("::1", 0))
    except OSError:
        return False
    return True


def _free_ipv6_port() -> int:
    with socket.socket(socket.AF_INET6) as s:
        s.bind(("::1", 0))
        return s.getsockname()[1]


@pytest.mark.skipif(not _ipv6_loopback(), reason="no IPv6 loopback on this machine")
def test_run_serves_on_ipv6_loopback(tmp_path):
    sim = FlockSimulator(birds=1, autoconfig_s=0.05).start()
    control, publish = (f"tcp://[::1]:{_free_ipv6_port()}" for _ in range(2))
    rig = flock_rig(tmp_path, sim.path, control, publish)
    try:
        with RunningDaemon(rig, control) as daemon:
            daemon.wait_for_state("streaming")
            with Subscriber(publish, agents=["alice"]) as sub:
                assert wait_until(lambda: sub.recv(0.2) is not None, 30.0)
            _, err = daemon.stop_by(signal.SIGTERM, DEADLINE)
            assert daemon.process.returncode == 0, err
            assert f"control {control}" in err
    finally:
        sim.stop()
