"""End to end in a subprocess: a simulated 12-bird flock on a pty (in this process) ->
``mocapd run`` -> a keep-all ``Subscriber`` here.

The postures must match what an Agent built from the same config computes offline from
the same frames (taken from the daemon's own ``sensors.flock`` messages), with
contiguous sequence numbers, triggered by the device's frames; an unplugged cable keeps the agent
publishing while status reports the device, and the frames come back by themselves
after a replug; SIGTERM puts the flock to sleep (B then G) and exits 0.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from support import wait_until

from mocapd.daemon.config import load_config
from mocapd.daemon.service import Service
from mocapd.drivers.capture import Direction, RecordType, open_capture
from mocapd.drivers.frame import SensorFrame
from mocapd.mocap.calibration import Calibration
from mocapd.mocap.placement import load_profile
from mocapd.protocol import ControlClient, Subscriber
from mocapd.rotations import quat_multiply, rotvec_to_quat
from mocapd.simulators.flock import FlockSimulator, default_source
from mocapd.simulators.source import TrackSource

BIRDS = 12
PYTHON = sys.executable


def _moving_source() -> TrackSource:
    """Every bird turning and swaying slowly around the default static poses."""
    base = default_source(BIRDS).sample(0.0)
    t = np.arange(0.0, 4.0, 0.01)
    phase = np.arange(BIRDS) * 0.4
    sway = 0.03 * np.sin(2 * np.pi * 0.5 * t[:, None] + phase[None])
    position = base.position[None] + sway[..., None] * np.array([1.0, 0.5, -0.5])
    rotvec = np.zeros((len(t), BIRDS, 3))
    rotvec[..., 1] = 0.4 * np.sin(2 * np.pi * 0.25 * t[:, None] + phase[None])
    rotvec[..., 0] = 0.2 * np.sin(2 * np.pi * 0.4 * t[:, None] + phase[None])
    orientation = quat_multiply(rotvec_to_quat(rotvec), base.orientation[None])
    return TrackSource(t, position, orientation, loop=True)


def _write_rig(tmp: Path, port: str) -> Path:
    profile = load_profile("default-12")
    Calibration(segments=profile.segments, offsets=np.tile([1.0, 0, 0, 0], (BIRDS, 1)),
                location_offset=np.zeros(3), pelvis_height=1.0).save(tmp / "cal.json")
    rig = tmp / "rig.toml"
    rig.write_text(textwrap.dedent(f"""
        [daemon]
        control = "ipc://{tmp}/control"
        publish = "ipc://{tmp}/publish"
        rate = 30.0
        status_interval = 0.2

        [[devices]]
        name = "flock"
        model = "flock"
        watchdog = 0.5
        backoff = [0.2]
        record = "flock.mcr"
        [devices.link]
        port = "{port}"
        [devices.settings]
        birds = {BIRDS}
        point_wait_s = 0.05
        autoconfig_wait_s = 0.15
        status_wait_s = 0.05
        command_wait_s = 0.0

        [[agents]]
        name = "alice"
        [[agents.actions]]
        kind = "live-mocap"
        name = "live"
        start = true
        duration = 0.0
        [agents.actions.params]
        calibration = "cal.json"
        tracker_axes = ["+z", "-x", "-y"]
        tracker_origin = [0.0, 2.2, -1.0]
        fade = 0.2
        stale = 0.1
        """), encoding="utf-8")
    return rig


class Collector:
    """A keep-all subscriber draining the daemon in a thread."""

    def __init__(self, endpoint: str) -> None:
        self.sub = Subscriber.recorder(endpoint, topics=("posture", "skeleton", "sensors",
                                                         "status"))
        self.messages: list = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.sub.recv(0.1)
            if msg is not None:
                self.messages.append(msg)

    def since(self, index: int, kind: str | None = None) -> list:
        return [m for m in self.messages[index:] if kind is None or m.kind == kind]

    def wait_for(self, predicate, timeout: float) -> bool:
        return wait_until(predicate, timeout)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sub.close()


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("e2e")
    sim = FlockSimulator(birds=BIRDS, source=_moving_source(), autoconfig_s=0.05).start()
    rig = _write_rig(tmp, sim.path)
    proc = subprocess.Popen([PYTHON, "-m", "mocapd", "-v", "run", "--config", str(rig)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    collector = Collector(f"ipc://{tmp}/publish")
    control = ControlClient(f"ipc://{tmp}/control", timeout=3.0)
    try:
        ok = collector.wait_for(lambda: len(collector.since(0, "sensors")) > 100, 60.0)
        assert ok, proc.stderr.read() if proc.poll() is not None else "no frames"
        yield {"proc": proc, "sim": sim, "collector": collector, "control": control,
               "rig": rig}
    finally:
        control.close()
        collector.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        sim.stop()


def _frame(msg) -> SensorFrame:
    body = msg.body
    return SensorFrame(device=body.device, sequence=body.seq,
                       position=body.positions.astype(np.float64),
                       orientation=body.orientations.astype(np.float64),
                       valid=body.valid.copy(), received_ns=body.stamps.receive_ns,
                       decoded_ns=body.stamps.decode_ns or 0)


def test_postures_match_the_offline_agent_on_the_device_frames(daemon):
    collector: Collector = daemon["collector"]
    start = len(collector.messages)
    assert collector.wait_for(
        lambda: len(collector.since(start, "sensors")) > 80
        and len([m for m in collector.since(start, "posture")
                 if m.stamps.receive_ns is not None]) > 60, 60.0)
    messages = collector.since(start)
    postures = [m for m in messages if m.kind == "posture"]

    # contiguous sequence numbers: nothing lost between daemon and a keep-all subscriber
    seqs = [m.seq for m in postures]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert collector.sub.gaps["posture.alice"] == 0
    # every frame the daemon took is published; only frames its hand-over had to drop
    # (an overloaded loop; counted in status) may be missing
    dropped = daemon["control"].status().daemon.dropped
    assert collector.sub.gaps["sensors.flock"] <= dropped

    # postures follow the device's frames: each one triggered by a frame carries that
    # frame's receive time, in order, and no frame triggers two postures (a loaded loop
    # that finds several frames waiting solves the newest; how many postures per frame
    # a machine manages is a figure of ``make bench``, not a test). Frames decoded from
    # one serial read share its receive time: a time triggers at most as many postures
    # as frames carry it.
    triggered = [m for m in postures if m.stamps.receive_ns is not None]
    sensor_times = [m.stamps.receive_ns for m in messages if m.kind == "sensors"]
    frame_times = set(sensor_times)
    trigger_times = [m.stamps.receive_ns for m in triggered]
    assert trigger_times == sorted(trigger_times)
    per_frame_time = Counter(sensor_times)
    for when, count in Counter(trigger_times[5:]).items():
        assert count <= per_frame_time[when], (when, count)
    assert set(trigger_times[5:]) <= frame_times  # the first may predate the collection
    assert daemon["control"].status().devices[0].rate_hz > 0

    # offline: the same config, the same frames, the same times
    offline = Service(load_config(daemon["rig"]))
    try:
        rt = offline.agents["alice"]
        agent, live = rt.agent, rt.consumers["live"]
        compared = 0
        fed: set[int] = set()
        for m in messages:
            if m.kind == "sensors":
                live.feed(_frame(m))
                fed.add(m.stamps.receive_ns)
            elif m.kind == "posture" and m.stamps.receive_ns is not None:
                posture = agent.update(max(m.stamps.receive_ns * 1e-9, agent.time or 0.0))
                if m.stamps.receive_ns not in fed:
                    continue  # its frame was published before the collection started
                if agent.effective_weights()["live"] < 1.0 or m.actions[0].weight < 1.0:
                    continue
                np.testing.assert_allclose(m.dof, posture.dof, atol=2e-4)
                np.testing.assert_allclose(m.gm[:3, 3], posture.gm[:3, 3], atol=1e-5)
                np.testing.assert_allclose(m.joints, agent.kinematics.joint_positions(),
                                           atol=1e-4)
                compared += 1
        assert compared > 40
        # the input moved, so this compared many different postures
        dofs = np.array([m.dof for m in triggered])
        assert np.ptp(dofs, axis=0).max() > 0.1
    finally:
        offline.stop()


def test_unplugged_device_agent_keeps_publishing_and_frames_come_back(daemon):
    collector: Collector = daemon["collector"]
    sim: FlockSimulator = daemon["sim"]
    start = len(collector.messages)
    sim.server.unplug()

    def device_state() -> str:
        statuses = collector.since(start, "status")
        return statuses[-1].body.devices[0].state if statuses else ""

    assert collector.wait_for(lambda: device_state() in ("waiting_for_port", "resetting"),
                              5.0), device_state()
    unplugged_at = len(collector.messages)

    def idle() -> list:
        return collector.since(unplugged_at, "posture")

    # the agent keeps publishing without its device, and the live action fades out
    assert collector.wait_for(lambda: len(idle()) >= 10 and idle()[-1].actions[0].weight < 0.1,
                              30.0), [m.actions[0].weight for m in idle()]
    assert all(m.stamps.receive_ns is None for m in idle()[3:])
    sim.server.replug()
    back = len(collector.messages)
    assert collector.wait_for(
        lambda: len([m for m in collector.since(back, "posture")
                     if m.stamps.receive_ns is not None]) > 20, 10.0)
    assert device_state() == "streaming"
    faults = collector.since(start, "status")[-1].body.devices[0].faults
    assert faults.get("link_lost", 0) + faults.get("watchdog", 0) >= 1
    live = collector.since(back, "posture")[-1].actions[0]
    assert live.name == "live" and live.weight > 0.9


def test_sigterm_puts_the_flock_to_sleep_and_exits_0(daemon):
    proc: subprocess.Popen = daemon["proc"]
    sim: FlockSimulator = daemon["sim"]
    assert sim.device.streaming
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(30) == 0, proc.stderr.read()
    # B (point) then G (sleep), as the simulator's thread reads them
    assert wait_until(lambda: sim.device.sleeping and not sim.device.streaming, 10.0)
    # the recording configured from the start is complete: the handshake, the stream, the
    # reconnect after the unplug, and the shutdown commands as the last host bytes
    capture = open_capture(daemon["rig"].parent / "flock.mcr")
    sent = [r.payload for r in capture.records()
            if r.type is RecordType.SERIAL and r.direction is Direction.HOST_TO_DEVICE]
    assert sent[-2:] == [b"B", b"G"]
    assert sent.count(b"@") >= 2  # STREAM once per session: before and after the unplug


def test_bad_config_exits_2_naming_file_line_and_key(tmp_path):
    rig = tmp_path / "bad.toml"
    rig.write_text('[daemon]\ncontrol = "tcp://0.0.0.0:7700"\n\n[[agents]]\nname = "a"\n')
    result = subprocess.run([PYTHON, "-m", "mocapd", "run", "--config", str(rig)],
                            capture_output=True, text=True, timeout=60,
                            env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert result.returncode == 2
    assert f"{rig}:2: daemon.control:" in result.stderr and "CURVE" in result.stderr


def _agent_only_rig(tmp_path: Path, control: str, publish: str) -> Path:
    rig = tmp_path / "nod.toml"
    rig.write_text(textwrap.dedent(f"""
        [daemon]
        control = "{control}"
        publish = "{publish}"
        [[agents]]
        name = "alice"
        [[agents.actions]]
        kind = "nod"
        start = true
        """), encoding="utf-8")
    return rig


def test_sigint_stops_the_daemon_with_exit_0(tmp_path):
    rig = _agent_only_rig(tmp_path, f"ipc://{tmp_path}/c", f"ipc://{tmp_path}/p")
    proc = subprocess.Popen([PYTHON, "-m", "mocapd", "run", "--config", str(rig)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with Subscriber(f"ipc://{tmp_path}/p", agents=["alice"]) as sub:
            deadline = time.monotonic() + 60
            while (msg := sub.recv(0.5)) is None and time.monotonic() < deadline:
                assert proc.poll() is None, proc.stderr.read()
            assert msg is not None
        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def test_an_endpoint_in_use_exits_1_before_any_device_starts(tmp_path):
    import zmq

    ctx = zmq.Context.instance()
    taken = ctx.socket(zmq.PUB)
    taken.linger = 0
    port = taken.bind_to_random_port("tcp://127.0.0.1")
    try:
        rig = _agent_only_rig(tmp_path, f"ipc://{tmp_path}/c", f"tcp://127.0.0.1:{port}")
        result = subprocess.run([PYTHON, "-m", "mocapd", "run", "--config", str(rig)],
                                capture_output=True, text=True, timeout=60)
        assert result.returncode == 1
        assert "could not start" in result.stderr and "in use" in result.stderr
    finally:
        taken.close()
