"""``mocapd run`` stops on SIGINT and SIGTERM at once, even in the middle of a device
handshake, and serves on IPv6 loopback.

The handshake is made to wait 30 s (a flock whose answers are all lost, with a 30 s
settle wait): a daemon that exits well before that was stopped by the signal, not by
the wait running out. ``benchmarks/bench_shutdown.py`` measures how fast.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from support import wait_until

from mocapd.protocol import ControlClient, Subscriber
from mocapd.simulators.faults import FaultInjector
from mocapd.simulators.flock import FlockSimulator

LONG = 30.0
DEADLINE = 15.0  # below LONG


def _rig(tmp: Path, port: str, control: str, publish: str, settings: str = "") -> Path:
    rig = tmp / "rig.toml"
    rig.write_text(f"""
[daemon]
control = "{control}"
publish = "{publish}"
[[devices]]
name = "flock"
model = "flock"
short_waits = true
[devices.link]
port = "{port}"
[devices.settings]
{settings}
[[agents]]
name = "alice"
[[agents.actions]]
kind = "breathing"
name = "breath"
start = true
""", encoding="utf-8")
    return rig


def _device_state(client: ControlClient) -> str:
    try:
        return client.status().devices[0].state
    except Exception:  # not serving yet
        return ""


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_run_exits_at_once_on_a_signal_during_a_handshake(tmp_path, signum):
    faults = FaultInjector()
    faults.stall(3600.0, at=time.monotonic())
    sim = FlockSimulator(birds=1, autoconfig_s=0.05, faults=faults).start()
    rig = _rig(tmp_path, sim.path, f"ipc://{tmp_path}/control", f"ipc://{tmp_path}/publish",
               f"point_wait_s = {LONG}")
    proc = subprocess.Popen([sys.executable, "-m", "mocapd", "run", "--config", str(rig)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    client = ControlClient(f"ipc://{tmp_path}/control", timeout=2.0)
    try:
        assert wait_until(lambda: _device_state(client) == "initialising"
                          or proc.poll() is not None, 60.0)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=DEADLINE)
        assert proc.returncode == 0, err
        assert "did not stop" not in err
    finally:
        client.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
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
    rig = _rig(tmp_path, sim.path, control, publish)
    proc = subprocess.Popen([sys.executable, "-m", "mocapd", "run", "--config", str(rig)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    client = ControlClient(control, timeout=2.0)
    try:
        assert wait_until(lambda: _device_state(client) == "streaming"
                          or proc.poll() is not None, 60.0)
        assert proc.poll() is None, proc.communicate()
        with Subscriber(publish, agents=["alice"]) as sub:
            assert wait_until(lambda: sub.recv(0.2) is not None, 30.0)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=DEADLINE)
        assert proc.returncode == 0, err
        assert f"control {control}" in err
    finally:
        client.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        sim.stop()
