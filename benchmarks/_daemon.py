"""What the daemon benchmarks share: ``mocapd run`` (and a simulated Flock) in child
processes that die with the benchmark, free loopback endpoints, the TOML of their agents
and devices, waiting until a daemon publishes, and stopping them all.
"""

from __future__ import annotations

import contextlib
import ctypes
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from mocapd.protocol import Subscriber

#: the trackers' axes in the humanoid's frame for a Flock lying as the simulator's does
TRACKER_AXES = 'tracker_axes = ["+z", "-x", "-y"]'


def die_with_parent() -> None:
    """In the child: get SIGTERM when the benchmark dies, even by SIGKILL (Linux)."""
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def free_port() -> int:
    """A TCP port on loopback that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_endpoint() -> str:
    """``tcp://127.0.0.1:PORT`` on a port that is free now."""
    return f"tcp://127.0.0.1:{free_port()}"


def nodding_agent(name: str) -> str:
    """The TOML of agent ``name`` driven by the output rate alone: a nod and breathing."""
    return textwrap.dedent(f"""
        [[agents]]
        name = "{name}"
        [[agents.actions]]
        kind = "nod"
        name = "nod"
        start = true
        [[agents.actions]]
        kind = "breathing"
        name = "breath"
        start = true
        """)


def live_mocap_agent(name: str = "alice", params: str = TRACKER_AXES) -> str:
    """The TOML of agent ``name`` driven by live mocap (action ``live``, started, without
    an end), ``params`` the lines of its ``[agents.actions.params]``."""
    return textwrap.dedent(f"""
        [[agents]]
        name = "{name}"
        [[agents.actions]]
        kind = "live-mocap"
        name = "live"
        start = true
        duration = 0.0
        [agents.actions.params]
        """) + textwrap.dedent(params).strip() + "\n"


def run_daemon(rig: Path, *, stdout: int | None = subprocess.DEVNULL,
               stderr: int | None = subprocess.PIPE, env: dict[str, str] | None = None,
               cwd: str | None = None) -> subprocess.Popen:
    """``mocapd run --config RIG`` in a child that dies with the benchmark."""
    return subprocess.Popen([sys.executable, "-m", "mocapd", "run", "--config", str(rig)],
                            stdout=stdout, stderr=stderr, text=True, env=env, cwd=cwd,
                            preexec_fn=die_with_parent)


def flock_simulator(birds: int, *, env: dict[str, str] | None = None,
                    cwd: str | None = None) -> tuple[subprocess.Popen, str]:
    """``mocapd sim flock --birds N`` in a child that dies with the benchmark, and the
    serial port it serves."""
    sim = subprocess.Popen([sys.executable, "-m", "mocapd", "sim", "flock", "--birds",
                            str(birds)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                           text=True, env=env, cwd=cwd, preexec_fn=die_with_parent)
    assert sim.stdout is not None
    return sim, sim.stdout.readline().split("serial port:")[-1].strip()


def wait_for_posture(daemon: subprocess.Popen, endpoint: str, agent: str,
                     timeout: float = 60.0) -> None:
    """Return once a subscriber of ``endpoint`` got a message of ``agent``; RuntimeError
    (with the daemon's stderr, if piped) if the daemon ends or ``timeout`` passes first."""
    with Subscriber(endpoint, agents=[agent]) as probe:
        deadline = time.monotonic() + timeout
        while probe.recv(0.5) is None:
            if daemon.poll() is not None or time.monotonic() > deadline:
                err = daemon.stderr.read() if daemon.stderr is not None else ""
                raise RuntimeError(f"the daemon did not publish: {err}")


def stop(procs: list[subprocess.Popen], timeout: float = 10.0) -> None:
    """SIGTERM to every process still running, then wait; SIGKILL to one that does not
    end within ``timeout``."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)
