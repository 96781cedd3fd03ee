"""Latency of the daemon on loopback with a simulated 12-bird flock.

A ``FlockSimulator`` (12 birds, group mode, 115200 baud) runs in this process on a pty,
``mocapd run`` in a subprocess, a keep-all ``Subscriber`` in a third process (as a real
client: not sharing a Python interpreter with the simulator).

The rig (``--rig``, recorded in the JSON): ``performer`` (the default) streams what
``mocapd sim flock --motion warm_up --loop --ert`` does, a performer moving, and the
agent "alice" tracks it with the simulated transmitter's axes and origin and the
calibration its still start gives (computed from the simulator's known sensor mounting),
so the solver sees the frames of a calibrated performer; ``static`` is the rig of the
earlier figures: the simulator's static sensor poses and an identity calibration, whose
solved knees, hips and elbows lie far outside their limits on nearly every frame.

The agent's actions (``--actions``, recorded in the JSON): ``layered`` (the default) is
live mocap with two more actions blended into its posture, breathing and an endless nod,
both added (the full pipeline the latency targets name); ``live`` is live mocap alone,
the agent of the figures before 2026-12-24 night (its one-action frame is the agent's
shortest path).

The daemon (``--daemon-warm-up``, recorded in the JSON): ``on`` (the default, as
``[daemon] warm_up``'s) runs the agent's frame and its posture's encoding again, dropped,
shortly before the next device frame is due; ``off`` does not (as in every earlier
figure). The client (``--client-warm-up``, recorded in the JSON): ``on`` (the default, as
``Subscriber``'s) decodes the last posture again, unused, shortly before the next is due
(``Subscriber(warm_up=True)``); ``off`` does not (as in every earlier figure).

Measured per posture:

- ``end_to_end``: from the simulator's write of the frame's last bytes to the pty (its
  tap's time stamp, the latest write before the daemon's ``receive_ns``) to the moment
  the client holds the decoded posture (one host: one monotonic clock);
- ``daemon``: ``publish_ns - receive_ns`` (the daemon's own stamps: hand-over, live-mocap
  solve, blend, FK, encode);
- publish jitter: the spread of the intervals between consecutive postures against the
  spread of the frames' receive intervals (the device's own jitter);
- the daemon's CPU share at the device's full rate, from ``/proc/<pid>/stat``;
- ``floor``: in the same run, interleaved with the pipeline's frames, what the bare hops
  cost: this process writes a frame of the same size to a second pty, a bare Python
  process reads that pty with ``select`` and republishes each frame's bytes on a ZeroMQ
  PUB socket over loopback TCP, and a bare SUB socket in a third process holds them (no
  decoding, solving, blending or encoding). The floor runs through the whole measurement
  beside the pipeline, one frame per device frame period on its own clock (between the
  device's frames, not in step with them), so both see the same machine and load. The
  report gives the pipeline's end-to-end figures over the floor's (``ratio_to_floor``).

``--kernel-times`` (recorded in the JSON as ``kernel_calls``) runs the daemon through
``_kernel_times.py``, which times each compiled kernel's call alone: per kernel its calls
per posture and the percentiles of one call, the sum of the medians of those that run in
every frame (each once between the frame's receive and its publish: the driver's early
read comes before the receive stamp), the daemon's Python between them (its receive ->
publish median less that sum), and what end to end would be without that Python, with
its ratio to the floor: the best a daemon of these compiled stages could do. With the
daemon's warm-up on, the agent's kernel also runs in the rehearsals (warmer calls):
``--daemon-warm-up off`` gives a frame's calls alone. The timers cost a little themselves.

Run: ``.venv/bin/python benchmarks/bench_latency.py [--seconds S] [--rig performer|static]
[--actions layered|live] [--daemon-warm-up on|off] [--client-warm-up on|off]
[--kernel-times] [--out FILE]``.
Writes ``benchmarks/results/latest/latency.json``. Figures depend on the machine's load.
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import json
import os
import platform
import select
import shutil
import struct
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
import tty
from collections.abc import Callable
from pathlib import Path

import numpy as np
from _daemon import die_with_parent, free_tcp_endpoint, live_mocap_agent
from _results import result_path

from mocapd.evaluation.ground_truth import (
    TRANSMITTER_AXES,
    TRANSMITTER_ORIGIN,
    rig_performer,
    sensor_mounts,
)
from mocapd.evaluation.motions import warm_up
from mocapd.evaluation.segment_poses import segment_poses
from mocapd.mocap.calibration import Calibration
from mocapd.mocap.placement import load_profile
from mocapd.models.humanoid import build_humanoid
from mocapd.protocol import Subscriber
from mocapd.rotations import quat_conjugate
from mocapd.simulators.flock import FlockSimulator
from mocapd.simulators.pty_server import Direction
from mocapd.simulators.source import TrackSource

HERE = Path(__file__).resolve().parent
BIRDS = 12
#: the placement the performer wears and the agent tracks
PLACEMENT = "default-12"
#: mounting seed of the performer's sensors (``mocapd sim --motion``'s)
MOUNT_SEED = 1
#: seconds of warm-up motion after its 2 s still start; the lap repeats (``--loop``)
WARM_UP_S = 20.0
#: the rigs: what the simulator streams and how the agent is calibrated
RIGS = {
    "performer": "a performer doing the looped warm-up (mocapd sim flock --motion warm_up "
                 "--loop --ert), the agent calibrated on its still start from the "
                 "simulator's sensor mounting, the simulated transmitter's axes and origin",
    "static": "the simulator's default static sensor poses, an identity calibration "
              "(the rig of the earlier figures: the solver's joint limits clamp on most "
              "frames)",
}
#: the agent's actions besides live mocap, as ``[[agents.actions]]`` TOML
ACTIONS = {
    "layered": textwrap.dedent("""
        [[agents.actions]]
        kind = "breathing"
        name = "breath"
        start = true
        [[agents.actions]]
        kind = "nod"
        name = "nod"
        start = true
        mode = "added"
        [agents.actions.params]
        count = 0
        """),
    "live": "",
}
#: what each set of actions is (recorded in the JSON)
ACTIONS_DESCRIPTION = {
    "layered": "live mocap with two more actions blended into its posture: breathing "
               "(added to the thorax and abdomen flexion) and an endless nod (added to "
               "the head's flexion)",
    "live": "live mocap alone (the rig of the figures before 2026-12-24 night: the "
            "agent's one-action frame)",
}
#: where the time goes, between the daemon's stamps and this process holding the posture
STAGES = {
    "pty (simulator write -> receive)": ("written", "receive"),
    "decode (receive -> decode)": ("receive", "decode"),
    "hand-over + solve (decode -> solve)": ("decode", "solve"),
    "blend + FK (solve -> blend)": ("solve", "blend"),
    "encode prep (blend -> publish)": ("blend", "publish"),
    "transport + decode in subscriber (publish -> held)": ("publish", "held"),
    "  of which transport (publish -> frame in the subscriber)": ("publish", "received"),
    "  of which decode in the subscriber (frame in -> held)": ("received", "held"),
}


#: bytes of one 12-bird group-mode Flock frame (position/quaternion record + address byte)
FLOOR_FRAME_BYTES = BIRDS * 15
#: floor frames per second: about the simulated Flock's group-mode frame rate here
FLOOR_RATE_HZ = 64.0
#: a floor frame starts with its number and the monotonic time of its write
_FLOOR_HEAD = struct.Struct("<qq")
#: a kernel that runs at least this often per posture counts as one of every frame's
KERNEL_EVERY_FRAME = 0.5


class WriteLog:
    """The simulator tap: monotonic times of every chunk written towards the host."""

    def __init__(self) -> None:
        self.times: list[int] = []
        self._lock = threading.Lock()

    def __call__(self, direction: Direction, data: bytes, t_ns: int) -> None:
        if direction == Direction.DEVICE_TO_HOST:
            with self._lock:
                self.times.append(t_ns)

    def last_before(self, t_ns: int) -> int | None:
        with self._lock:
            i = bisect.bisect_right(self.times, t_ns) - 1
            return self.times[i] if i >= 0 else None


def _other_device(port: str) -> str:
    """A second Flock no agent reads, with a short watchdog and back-off (--resets)."""
    return textwrap.dedent(f"""
        [[devices]]
        name = "other"
        model = "flock"
        watchdog = 0.3
        backoff = [0.1]
        [devices.link]
        port = "{port}"
        [devices.settings]
        birds = 4
        point_wait_s = 0.05
        autoconfig_wait_s = 0.15
        status_wait_s = 0.05
        command_wait_s = 0.0
        """)


def performer_source() -> object:
    """The virtual performer ``mocapd sim flock --motion warm_up --loop`` streams: the
    warm-up (a still reference posture first) on the humanoid, sensors strapped on by
    :func:`rig_performer`'s mounting (seed :data:`MOUNT_SEED`), read by the simulated
    transmitter."""
    skeleton = build_humanoid()
    times, dof, gm = warm_up(skeleton, seconds=WARM_UP_S)
    profile = load_profile(PLACEMENT)
    seg_pos, seg_quat = segment_poses(skeleton, dof, gm, profile.segments)
    return rig_performer(TrackSource(times, seg_pos, seg_quat, loop=True),
                         len(profile.segments), seed=MOUNT_SEED)


def performer_calibration() -> Calibration:
    """The calibration the performer's still start gives, from the known mounting (what
    ``mocapd calibrate --simulate`` measures, without its noise).

    In the reference posture every segment's world orientation is the identity (heading
    0), so a sensor reads its mount rotation and ``offset = mount^-1``. The pelvis sensor
    sits at the pelvis node plus its mount offset; the calibrator keeps the sensor's
    horizontal place and takes the node's rest height, so the location offset is the
    mount offset's height, negated."""
    skeleton = build_humanoid()
    profile = load_profile(PLACEMENT)
    mounts = sensor_mounts(len(profile.segments), MOUNT_SEED)
    pos, _ = segment_poses(skeleton, skeleton.rest_dof[None], skeleton.rest_gm[None],
                           profile.segments)
    pelvis = mounts[0]
    return Calibration(segments=list(profile.segments),
                       offsets=quat_conjugate(np.stack([m.rotation for m in mounts])),
                       location_offset=np.array([0.0, -float(pelvis.offset[1]), 0.0]),
                       pelvis_height=float(pos[0, pelvis.segment, 1]))


#: the name the profiling harness (and earlier scripts) import
_free_tcp_endpoint = free_tcp_endpoint


def _rig(tmp: Path, port: str, control: str, publish: str, extra: str = "",
         rig: str = "static", actions: str = "live", warm_up: bool = True) -> Path:
    """The daemon's config (and its calibration file, ``cal.json`` next to it) for rig
    ``rig`` of :data:`RIGS` (default ``static``, as for the scripts written before the
    performer rig; ``measure`` passes its own) and the agent's ``actions`` of
    :data:`ACTIONS` (default ``live``, live mocap alone)."""
    if rig == "performer":
        performer_calibration().save(tmp / "cal.json")
        settings = "ert = true\n"
        params = f"""
            devices = ["flock"]
            placement = "{PLACEMENT}"
            calibration = "cal.json"
            tracker_axes = {json.dumps(list(TRANSMITTER_AXES))}
            tracker_origin = {json.dumps([float(v) for v in TRANSMITTER_ORIGIN])}
            """
    else:
        profile = load_profile(PLACEMENT)
        Calibration(segments=profile.segments, offsets=np.tile([1.0, 0, 0, 0], (BIRDS, 1)),
                    location_offset=np.zeros(3), pelvis_height=1.0).save(tmp / "cal.json")
        settings = ""
        params = """
            devices = ["flock"]
            calibration = "cal.json"
            tracker_axes = ["+z", "-x", "-y"]
            """
    path = tmp / "rig.toml"
    path.write_text(textwrap.dedent(f"""
        [daemon]
        control = "{control}"
        publish = "{publish}"
        publish_sensors = false
        warm_up = {"true" if warm_up else "false"}
        [[devices]]
        name = "flock"
        model = "flock"
        [devices.link]
        port = "{port}"
        [devices.settings]
        birds = {BIRDS}
        point_wait_s = 0.05
        autoconfig_wait_s = 0.15
        status_wait_s = 0.05
        command_wait_s = 0.0
        """) + settings + live_mocap_agent("alice", params) + ACTIONS[actions] + extra,
        encoding="utf-8")
    return path


def _child(*args: str) -> subprocess.Popen:
    """This script again in a child process (a client or a floor process)."""
    return subprocess.Popen([sys.executable, __file__, *args], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, preexec_fn=die_with_parent)


def _line(child: subprocess.Popen) -> str:
    assert child.stdout is not None
    return child.stdout.readline().strip()


def _cpu_ticks(pid: int) -> int:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime + stime


def _threads(pid: int) -> dict[str, tuple[int, int, int, int]]:
    """Per thread of process ``pid`` (by its OS name, ``name#tid`` where two share one):
    its user and system CPU ticks and its voluntary and involuntary context switches
    (Linux's ``/proc``; empty elsewhere or once the process is gone)."""
    out: dict[str, tuple[int, int, int, int]] = {}
    for task in sorted(Path(f"/proc/{pid}/task").glob("*")):
        try:
            name = (task / "comm").read_text().strip()
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
            status = dict(line.split(":\t", 1) for line in
                          (task / "status").read_text().splitlines() if ":\t" in line)
            row = (int(fields[11]), int(fields[12]), int(status["voluntary_ctxt_switches"]),
                   int(status["nonvoluntary_ctxt_switches"]))
        except (OSError, KeyError, ValueError, IndexError):
            continue
        out[name if name not in out else f"{name}#{task.name}"] = row
    return out


def _thread_figures(before: dict[str, tuple[int, int, int, int]],
                    after: dict[str, tuple[int, int, int, int]], seconds: float,
                    hz: int) -> dict[str, dict[str, float]]:
    """Each thread's CPU (percent of a core, user and system) and context switches per
    second between two :func:`_threads` snapshots ``seconds`` apart."""
    figures = {}
    for name, end in after.items():
        start = before.get(name)
        if start is None:
            continue
        user, system, voluntary, involuntary = (b - a for a, b in zip(start, end,
                                                                       strict=True))
        figures[name] = {"user_percent": round(100.0 * user / hz / seconds, 2),
                         "system_percent": round(100.0 * system / hz / seconds, 2),
                         "voluntary_switches_per_s": round(voluntary / seconds, 1),
                         "involuntary_switches_per_s": round(involuntary / seconds, 1)}
    return figures


def _kernel_figures(times_ns: dict[str, list[int]], postures: int, end_to_end_us: float,
                    daemon_us: float, floor_us: float) -> dict:
    """``kernel_calls`` of the result (see the module's doc) from each kernel's call
    durations and the run's medians."""
    kernels = {}
    every_frame = 0.0
    for name, calls in times_ns.items():
        if not calls:
            continue
        us = np.asarray(calls, dtype=float) / 1e3
        per_posture = len(calls) / postures
        figures = {"calls_per_posture": round(per_posture, 2),
                   **{f"p{q}_us": round(float(np.percentile(us, q)), 1)
                      for q in (10, 25, 50, 75, 90)}}
        kernels[name] = figures
        if per_posture >= KERNEL_EVERY_FRAME:
            every_frame += figures["p50_us"]
    between = daemon_us - every_frame
    without = end_to_end_us - between
    return {"kernels": kernels,
            "every_frame_sum_of_medians_us": round(every_frame, 1),
            "daemon_python_between_us": round(between, 1),
            "end_to_end_without_it_us": round(without, 1),
            "its_ratio_to_floor": round(without / floor_us, 2)}


def _stats(values_us: list[float]) -> dict[str, float]:
    a = np.asarray(values_us)
    return {"samples": int(a.size), "median_us": round(float(np.median(a)), 1),
            "p90_us": round(float(np.percentile(a, 90)), 1),
            "p99_us": round(float(np.percentile(a, 99)), 1),
            "max_us": round(float(a.max()), 1)}


def subscribe(endpoint: str, seconds: float, warm_up: bool = True) -> int:
    """The client process: a keep-all subscriber that prints, per frame-driven posture,
    its stamps and the time it held the decoded posture (one JSON object on stdout)."""
    rows = []
    with Subscriber.recorder(endpoint, agents=["alice"], topics=("posture",),
                             warm_up=warm_up) as sub:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # the stream has started
            msg = sub.recv(0.5)
            if msg is not None and msg.stamps.receive_ns is not None:
                break
        warm = time.monotonic() + 1.0
        while time.monotonic() < warm:
            sub.recv(0.1)
        print("ready", flush=True)
        _wait_for_go(sub.recv)
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            msg = sub.recv(0.5)
            if msg is None or msg.stamps.receive_ns is None:
                continue
            held = time.monotonic_ns()
            s = msg.stamps
            rows.append([s.receive_ns, s.decode_ns, s.solve_ns, s.blend_ns, s.publish_ns, held,
                         msg.received_ns])
        gaps = int(sum(sub.gaps.values()))
    print(json.dumps({"rows": rows, "gaps": gaps}), flush=True)
    return 0


def _wait_for_go(drain: Callable[[float], object]) -> None:
    """Keep draining (``drain(timeout)``) until the parent writes a line on stdin."""
    while not select.select([sys.stdin], [], [], 0)[0]:
        drain(0.05)
    sys.stdin.readline()


def floor_relay(path: str, endpoint: str) -> int:
    """The floor's middle process: read the pty with ``select`` and republish each frame's
    bytes on a PUB socket (nothing else: the cost of the hops alone)."""
    import zmq

    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)  # raw already (FloorWriter): no flush
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.linger = 0
    pub.bind(endpoint)
    buf = bytearray()
    with contextlib.suppress(KeyboardInterrupt):
        while True:
            if not select.select([fd], [], [], 1.0)[0]:
                continue
            chunk = os.read(fd, 4096)
            if not chunk:
                break
            buf += chunk
            while len(buf) >= FLOOR_FRAME_BYTES:
                pub.send(bytes(buf[:FLOOR_FRAME_BYTES]))
                del buf[:FLOOR_FRAME_BYTES]
    pub.close()
    ctx.term()
    return 0


def floor_subscribe(endpoint: str, seconds: float) -> int:
    """The floor's third process: a bare SUB socket; prints each frame's latency (write
    in the benchmark process to held here) as one JSON object."""
    import zmq

    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.linger = 0
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.connect(endpoint)

    def drain(timeout: float) -> list[bytes]:
        got = []
        if sub.poll(int(timeout * 1000)):
            while True:
                try:
                    got.append(sub.recv(zmq.NOBLOCK))
                except zmq.Again:
                    return got
        return got

    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not drain(0.5):
        pass
    print("ready", flush=True)
    _wait_for_go(drain)
    latencies, numbers = [], []
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        if not sub.poll(500):
            continue
        frame = sub.recv()
        held = time.monotonic_ns()
        number, written = _FLOOR_HEAD.unpack_from(frame)
        latencies.append((held - written) / 1e3)
        numbers.append(number)
    lost = int(numbers[-1] - numbers[0] + 1 - len(numbers)) if numbers else 0
    print(json.dumps({"latencies_us": latencies, "lost": lost}), flush=True)
    sub.close()
    ctx.term()
    return 0


class FloorWriter:
    """Writes floor frames (number, write time, padding) to a pty at a steady rate."""

    def __init__(self, rate_hz: float) -> None:
        self.master, slave = os.openpty()
        self.path = os.ttyname(slave)
        tty.setraw(slave)
        self._slave = slave  # kept open so the pty outlives the relay's reopening
        self.period = 1.0 / rate_hz
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="floor-writer", daemon=True)

    def start(self) -> FloorWriter:
        self._thread.start()
        return self

    def _run(self) -> None:
        pad = bytes(FLOOR_FRAME_BYTES - _FLOOR_HEAD.size)
        number = 0
        due = time.monotonic()
        while not self._stop.is_set():
            due += self.period
            self._stop.wait(max(0.0, due - time.monotonic()))
            with contextlib.suppress(OSError):
                os.write(self.master, _FLOOR_HEAD.pack(number, time.monotonic_ns()) + pad)
            number += 1

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2)
        for fd in (self.master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)


class Unplugger:
    """Unplugs and replugs a simulator's pty every ``period`` seconds (its device resets)."""

    def __init__(self, sim: FlockSimulator, period: float = 0.5) -> None:
        self.sim, self.period, self.cycles = sim, period, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="unplugger", daemon=True)

    def start(self) -> Unplugger:
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self.sim.server.unplug()
            if self._stop.wait(self.period):
                break
            self.sim.server.replug()
            self.cycles += 1

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


def measure(seconds: float, handoff: str = "loop", resets: bool = False,
            rig: str = "performer", actions: str = "layered",
            client_warm_up: bool = True, daemon_warm_up: bool = True,
            kernel_times: bool = False) -> dict:
    tap = WriteLog()
    moving = rig == "performer"
    sim = FlockSimulator(birds=BIRDS, autoconfig_s=0.05, tap=tap, ert=moving,
                         source=performer_source() if moving else None).start()
    other = FlockSimulator(birds=4, autoconfig_s=0.05).start() if resets else None
    unplugger = None
    tmp = Path(tempfile.mkdtemp(prefix="mocapd-bench-"))
    control, publish = free_tcp_endpoint(), free_tcp_endpoint()
    # "thread": the same pty through pyserial's alt:// URL (the same Serial class), which
    # the loop does not host, so the device thread reads it and hands frames over
    port = sim.path if handoff == "loop" else f"alt://{sim.path}?class=Serial"
    kernels_path = tmp / "kernels.json"
    launcher = [str(HERE / "_kernel_times.py"), str(kernels_path)] if kernel_times \
        else ["-m", "mocapd"]
    proc = subprocess.Popen([sys.executable, *launcher, "run", "--config",
                             str(_rig(tmp, port, control, publish,
                                      _other_device(other.path) if other else "", rig,
                                      actions, daemon_warm_up))],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=die_with_parent)
    client = _child("--subscriber", publish, "--seconds", str(seconds),
                    *(() if client_warm_up else ("--no-warm-up",)))
    writer = FloorWriter(FLOOR_RATE_HZ).start()
    floor_endpoint = free_tcp_endpoint()
    relay = _child("--floor-relay", writer.path, floor_endpoint)
    floor_client = _child("--floor-subscriber", floor_endpoint, "--seconds", str(seconds))
    try:
        if _line(client) != "ready":
            raise RuntimeError(proc.stderr.read() if proc.poll() is not None
                               else "the subscriber never saw a posture")
        if _line(floor_client) != "ready":
            raise RuntimeError("the floor's subscriber never saw a frame")
        load_before = os.getloadavg()
        hz = os.sysconf("SC_CLK_TCK")
        cpu0, t0 = _cpu_ticks(proc.pid), time.monotonic()
        threads0 = _threads(proc.pid)
        if other is not None:
            unplugger = Unplugger(other).start()
        for child in (client, floor_client):  # both measure the same seconds
            assert child.stdin is not None
            child.stdin.write("go\n")
            child.stdin.flush()
        out = json.loads(_line(client))
        elapsed = time.monotonic() - t0
        cpu = (_cpu_ticks(proc.pid) - cpu0) / hz / elapsed
        threads = _thread_figures(threads0, _threads(proc.pid), elapsed, hz)
        floor_out = json.loads(_line(floor_client))
        client.wait(10)
        floor_client.wait(10)
        if unplugger is not None:
            unplugger.stop()
    finally:
        if unplugger is not None:
            unplugger.stop()
        if other is not None:
            other.stop()
        for child in (client, floor_client, relay):
            if child.poll() is None:
                child.kill()
            child.wait(10)
        writer.stop()
        proc.terminate()
        proc.wait(10)
        sim.stop()
        kernel_ns = json.loads(kernels_path.read_text()) if kernels_path.is_file() else None
        shutil.rmtree(tmp, ignore_errors=True)
    if not out["rows"] or not floor_out["latencies_us"]:
        raise RuntimeError(f"nothing measured: {len(out['rows'])} postures, "
                           f"{len(floor_out['latencies_us'])} floor frames in {seconds} s")
    gaps = out["gaps"]
    end_to_end, daemon, publish, receive = [], [], [], []
    stages: dict[str, list[float]] = {k: [] for k in STAGES}
    for receive_ns, decode_ns, solve_ns, blend_ns, publish_ns, held, received in out["rows"]:
        written = tap.last_before(receive_ns)
        if written is not None:
            end_to_end.append((held - written) / 1e3)
        daemon.append((publish_ns - receive_ns) / 1e3)
        marks = {"written": written, "receive": receive_ns, "decode": decode_ns, "solve": solve_ns,
                 "blend": blend_ns, "publish": publish_ns, "received": received, "held": held}
        for name, (a, b) in STAGES.items():
            if marks[a] is not None and marks[b] is not None:
                stages[name].append((marks[b] - marks[a]) / 1e3)
        publish.append(publish_ns)
        receive.append(receive_ns)
    pipeline, floor = _stats(end_to_end), _stats(floor_out["latencies_us"])
    daemon_stats = _stats(daemon)
    if kernel_times and kernel_ns is None:
        raise RuntimeError("the daemon wrote no kernel times")
    pub_iv = np.diff(np.asarray(publish)) / 1e3
    rcv_iv = np.diff(np.asarray(receive)) / 1e3
    return {
        "benchmark": "latency",
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "device": f"simulated flock, {BIRDS} birds, group mode, 115200 baud"
                  + (", extended range transmitter" if moving else ""),
        "rig": rig,
        "rig_description": RIGS[rig],
        "actions": actions,
        "actions_description": ACTIONS_DESCRIPTION[actions],
        "client_warm_up": client_warm_up,
        "daemon_warm_up": daemon_warm_up,
        "handoff": handoff,
        "other_device_unplug_cycles": unplugger.cycles if unplugger else None,
        "transport": "ZeroMQ over loopback TCP (127.0.0.1)",
        "seconds": seconds,
        "postures": len(publish),
        "posture_rate_hz": round(len(publish) / seconds, 1),
        "sequence_gaps": gaps,
        "load_average_1_5_15_min": [round(x, 2) for x in load_before],
        "end_to_end_sim_write_to_decoded_posture": pipeline,
        "floor_pty_select_pub_sub": {**floor, "frames_lost": floor_out["lost"],
                                     "rate_hz": FLOOR_RATE_HZ},
        "ratio_to_floor": {"median": round(pipeline["median_us"] / floor["median_us"], 2),
                           "p99": round(pipeline["p99_us"] / floor["p99_us"], 2),
                           "p99_minus_floor_p99_us": round(pipeline["p99_us"]
                                                           - floor["p99_us"], 1)},
        "daemon_receive_to_publish": daemon_stats,
        "stages_median_us": {k: round(float(np.median(v)), 1) for k, v in stages.items()
                             if v},
        "publish_interval_us": {"mean": round(float(pub_iv.mean()), 1),
                                "std": round(float(pub_iv.std()), 1)},
        "receive_interval_us": {"mean": round(float(rcv_iv.mean()), 1),
                                "std": round(float(rcv_iv.std()), 1)},
        "publish_jitter_us": round(float(np.std(pub_iv - rcv_iv)), 1),
        "daemon_cpu_share_of_one_core": round(cpu, 3),
        "daemon_threads": threads,
        **({"kernel_calls": _kernel_figures(kernel_ns, len(publish), pipeline["median_us"],
                                            daemon_stats["median_us"], floor["median_us"])}
           if kernel_times else {}),
    }


def _summary(result: dict) -> str:
    """The figures side by side: pipeline, floor, their ratio and the stages."""
    p, f = result["end_to_end_sim_write_to_decoded_posture"], result["floor_pty_select_pub_sub"]
    r = result["ratio_to_floor"]
    cycles = result["other_device_unplug_cycles"]
    lines = [f"rig {result['rig']}, actions {result['actions']}, warm-up: daemon "
             f"{'on' if result['daemon_warm_up'] else 'off'}, client "
             f"{'on' if result['client_warm_up'] else 'off'}, hand-off "
             f"{result['handoff']}, load average "
             f"{result['load_average_1_5_15_min']}"
             + (f", another device unplugged {cycles} times meanwhile" if cycles else ""),
             f"{'':34}{'median us':>10}{'p99 us':>10}",
             f"{'pipeline (sim write -> held)':34}{p['median_us']:>10}{p['p99_us']:>10}",
             f"{'floor (pty -> PUB -> SUB)':34}{f['median_us']:>10}{f['p99_us']:>10}",
             f"{'ratio pipeline / floor':34}{r['median']:>10}{r['p99']:>10}",
             f"daemon CPU {result['daemon_cpu_share_of_one_core']} of a core, "
             f"{result['postures']} postures, {result['sequence_gaps']} sequence gaps",
             "stage medians (us):"]
    lines += [f"  {name:60}{v:>8}" for name, v in result["stages_median_us"].items()]
    threads = result.get("daemon_threads") or {}
    if threads:
        lines.append(f"daemon threads:{'user %':>24}{'system %':>10}{'wake-ups/s':>12}"
                     f"{'preempted/s':>13}")
        lines += [f"  {name:28}{t['user_percent']:>9}{t['system_percent']:>10}"
                  f"{t['voluntary_switches_per_s']:>12}{t['involuntary_switches_per_s']:>13}"
                  for name, t in threads.items()]
    kernels = result.get("kernel_calls")
    if kernels:
        lines.append(f"compiled calls (us):{'a posture':>23}{'p10':>8}{'median':>8}"
                     f"{'p90':>8}")
        lines += [f"  {'.'.join(name.split('.')[-2:]):36}{k['calls_per_posture']:>5}"
                  f"{k['p10_us']:>8}{k['p50_us']:>8}{k['p90_us']:>8}"
                  for name, k in kernels["kernels"].items()]
        lines.append(f"  every frame's, the medians' sum {kernels['every_frame_sum_of_medians_us']}"
                     f"; the daemon's Python between them {kernels['daemon_python_between_us']}"
                     f"; end to end without it {kernels['end_to_end_without_it_us']} "
                     f"({kernels['its_ratio_to_floor']}x the floor)")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--out", type=Path, default=result_path("latency"))
    parser.add_argument("--handoff", choices=("loop", "thread"), default="loop",
                        help="loop: the daemon loop reads the streaming port (the default); "
                             "thread: the device thread reads it and hands frames over "
                             "(as before; for comparison)")
    parser.add_argument("--rig", choices=tuple(RIGS), default="performer",
                        help="performer: a moving, calibrated performer (the default); "
                             "static: the static sensor poses and identity calibration "
                             "of the earlier figures")
    parser.add_argument("--actions", choices=tuple(ACTIONS), default="layered",
                        help="layered: live mocap with breathing and a nod added (the "
                             "default); live: live mocap alone (the earlier figures' agent)")
    parser.add_argument("--client-warm-up", choices=("on", "off"), default="on",
                        help="on: the client's Subscriber warms its decode up before each "
                             "posture is due (its default); off: it does not (as in every "
                             "earlier figure)")
    parser.add_argument("--daemon-warm-up", choices=("on", "off"), default="on",
                        help="on: the daemon runs each frame again shortly before the next "
                             "is due ([daemon] warm_up, its default); off: it does not (as "
                             "in every earlier figure)")
    parser.add_argument("--resets", action="store_true",
                        help="a second Flock in the daemon is unplugged and replugged every "
                             "0.5 s while the first one's latency is measured")
    parser.add_argument("--kernel-times", action="store_true",
                        help="time each compiled kernel's call in the daemon and report "
                             "what end to end would be without the Python between them")
    parser.add_argument("--subscriber", metavar="ENDPOINT", help=argparse.SUPPRESS)
    parser.add_argument("--floor-relay", nargs=2, metavar=("PTY", "ENDPOINT"),
                        help=argparse.SUPPRESS)
    parser.add_argument("--floor-subscriber", metavar="ENDPOINT", help=argparse.SUPPRESS)
    parser.add_argument("--no-warm-up", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.subscriber:
        return subscribe(args.subscriber, args.seconds, not args.no_warm_up)
    if args.floor_relay:
        return floor_relay(*args.floor_relay)
    if args.floor_subscriber:
        return floor_subscribe(args.floor_subscriber, args.seconds)
    result = measure(args.seconds, args.handoff, args.resets, args.rig, args.actions,
                     args.client_warm_up == "on", args.daemon_warm_up == "on",
                     args.kernel_times)
    text = json.dumps(result, indent=2)
    print(text)
    print(_summary(result), file=sys.stderr)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
