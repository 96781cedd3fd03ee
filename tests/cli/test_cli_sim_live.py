"""``mocapd sim MODEL`` on live simulators: wire faults (byte damage, stalls, unplugs) and
``--motion`` (the virtual performer), through the command line as a user runs it."""

from __future__ import annotations

import argparse
import os
import queue
import select
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import serial
from support import REPO, wait_until

from mocapd.cli import sim as sim_cli
from mocapd.cli.main import main
from mocapd.drivers import registry

ROOT = REPO
WIRE_OPTIONS = ("--replay", "--drop-rate", "--insert-rate", "--flip-rate", "--fault-seed",
                "--stall", "--unplug")
MOTION_OPTIONS = ("--motion", "--placement", "--seconds", "--noise-mm", "--noise-deg",
                  "--loop")
POINT = b"B"
RECORD = 12  # a flock's power-on POSITION/ANGLES record


def need(*models: str) -> None:
    missing = set(models) - set(registry.simulator_classes())
    if missing:
        pytest.skip(f"simulators not registered: {sorted(missing)}")


class Served:
    """``python -m mocapd sim ...`` in a subprocess; ``lines`` is what it printed."""

    def __init__(self, *argv: str) -> None:
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        self.started = time.monotonic()  # the simulator's clocks start no earlier
        self.proc = subprocess.Popen([sys.executable, "-m", "mocapd", "sim", *argv],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     bufsize=0, env=env)  # unbuffered: select sees lines
        self.lines: list[str] = []

    def read_line(self, timeout: float = 30.0) -> str:
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        if not ready:
            raise AssertionError(f"mocapd sim printed nothing in {timeout} s")
        line = self.proc.stdout.readline().decode()
        if not line:
            raise AssertionError(f"mocapd sim exited: {self.proc.wait()}, "
                                 f"{self.proc.stderr.read().decode()}")
        self.lines.append(line.rstrip("\n"))
        return self.lines[-1]

    def path(self) -> str:
        line = self.read_line()
        marker = "serial port: "
        assert marker in line, line
        return line.split(marker, 1)[1].split(" ", 1)[0]

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(10.0)
        finally:
            self.proc.stdout.close()
            self.proc.stderr.close()


@pytest.fixture
def serve():
    started: list[Served] = []

    def start(*argv: str) -> Served:
        started.append(Served(*argv))
        return started[-1]

    yield start
    for served in started:
        if served.proc.poll() is None:
            served.proc.kill()
            served.proc.wait(5.0)


def point_replies(path: str, count: int) -> list[bytes]:
    with serial.Serial(path, 115200, timeout=0.3) as port:
        replies = []
        for _ in range(count):
            port.write(POINT)
            replies.append(port.read(RECORD))
        return replies


# -- help and refusals -------------------------------------------------------------------


@pytest.mark.parametrize("model", ["flock", "fastrak", "liberty", "xsens-can"])
def test_models_with_a_wire_list_the_wire_and_motion_options(model, capsys):
    need(model)
    with pytest.raises(SystemExit) as exit_:
        main(["sim", model, "--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    for option in WIRE_OPTIONS + MOTION_OPTIONS:
        assert option in text, option


def test_hydra_help_hides_the_wire_options_and_the_command_refuses_them(capsys, tmp_path):
    need("hydra")
    with pytest.raises(SystemExit):
        main(["sim", "hydra", "--help"])
    text = capsys.readouterr().out
    for option in WIRE_OPTIONS:
        assert option not in text, option
    for option in MOTION_OPTIONS:
        assert option in text, option
    assert main(["sim", "hydra", "--drop-rate", "0.1", "--duration", "0.1"]) == 2
    assert "--drop-rate: the hydra simulator serves no wire" in capsys.readouterr().err
    capture = tmp_path / "h.mcr"
    capture.write_bytes(b"")
    assert main(["sim", "hydra", "--replay", str(capture), "--unplug", "1"]) == 2
    assert "--replay, --unplug: the hydra simulator serves no wire" in capsys.readouterr().err


def test_bad_motion_options_are_usage_errors(tmp_path, capsys):
    need("flock")
    assert main(["sim", "flock", "--motion", str(tmp_path / "none.bvh")]) == 2
    assert "none.bvh" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        main(["sim", "flock", "--motion", "warm_up", "--seconds", "0"])
    assert exit_.value.code == 2
    assert "argument --seconds: '0' is not a duration" in capsys.readouterr().err
    assert main(["sim", "flock", "--motion", "warm_up", "--placement", "no-such"]) == 2
    assert "no placement profile" in capsys.readouterr().err
    capture = tmp_path / "x.mcr"
    capture.write_bytes(b"")
    assert main(["sim", "flock", "--motion", "warm_up", "--replay", str(capture)]) == 2
    assert "exclude each other" in capsys.readouterr().err


# -- wire faults on a live serial simulator ----------------------------------------------


def test_live_flock_byte_faults_damage_what_it_sends(serve):
    need("flock")
    clean = serve("flock", "--duration", "30")
    replies = point_replies(clean.path(), 10)
    assert replies[0] and len(replies[0]) == RECORD
    assert all(r == replies[0] for r in replies)  # a still bird: the same record each time
    assert clean.stop() == 0
    noisy = serve("flock", "--flip-rate", "0.2", "--fault-seed", "3", "--duration", "30")
    damaged = point_replies(noisy.path(), 10)
    assert all(len(r) == RECORD for r in damaged)  # flips keep the length
    assert sum(r != replies[0] for r in damaged) >= 5
    assert noisy.stop() == 0


def _stalled_point(serve, stall: float) -> bool:
    """Serve a flock stalled for ``stall`` s from the start and POINT it: True if the
    first POINT was swallowed and one once the stall was over answered; False if the
    first was answered, which the stall allows only once it has ended."""
    served = serve("flock", "--stall", f"0:{stall:g}", "--duration", "40")
    path = served.path()
    with serial.Serial(path, 115200, timeout=0.3) as port:
        port.write(POINT)
        first = port.read(RECORD)
        if first:
            assert time.monotonic() - served.started >= stall, first  # never before
            assert served.stop() == 0
            return False
        replies: list[bytes] = []

        def answered() -> bool:  # once the stall is over, a POINT gets its record
            port.reset_input_buffer()
            port.write(POINT)
            replies.append(port.read(RECORD))
            return len(replies[-1]) == RECORD

        assert wait_until(answered, 60.0)
        assert time.monotonic() - served.started >= stall  # the stall lasted what was asked
    assert served.stop() == 0
    return True


def test_live_flock_stall_swallows_what_it_would_have_sent(serve):
    # The stall runs from when the simulator serves (after this process started it). A
    # 2 s stall holds the first POINT on a quiet machine; where that POINT came after it
    # (a loaded machine was slow to send it) the test cannot tell, and runs again with a
    # 10 s stall: long enough that the first POINT falls inside it on a loaded machine.
    need("flock")
    assert _stalled_point(serve, 2.0) or _stalled_point(serve, 10.0), (
        "no POINT fell inside even the 10 s stall")


@pytest.mark.parametrize("model", ["flock", "fastrak", "xsens-can"])
def test_live_unplug_removes_the_path_and_replug_brings_it_back(model, serve):
    need(model)
    served = serve(model, "--unplug", "0.5:1.0", "--duration", "30")
    line = served.read_line()
    path = line.split("serial port: ", 1)[1].split(" ", 1)[0]
    assert os.path.exists(path)
    first = os.path.realpath(path)
    assert wait_until(lambda: not os.path.lexists(path), 60.0), "never unplugged"
    assert wait_until(lambda: os.path.exists(path), 60.0), "never replugged"
    assert os.path.realpath(path).startswith("/dev/")
    assert first.startswith("/dev/")
    if model == "flock":
        assert len(point_replies(path, 1)[0]) == RECORD  # powered up and answering
    assert served.stop() == 0


def test_unplug_without_seconds_stays_unplugged(serve):
    need("flock")
    served = serve("flock", "--unplug", "0.3", "--duration", "30")
    path = served.path()
    assert wait_until(lambda: not os.path.lexists(path), 60.0)
    time.sleep(0.5)  # a window in which it must not come back
    assert not os.path.lexists(path)
    assert served.stop() == 0


# -- the virtual performer ---------------------------------------------------------------


def performer_args(**overrides) -> argparse.Namespace:
    values = dict(motion="warm_up", seconds=0.5, placement="default-12", noise_mm=0.0,
                  noise_deg=0.0, loop=False)
    values.update(overrides)
    return argparse.Namespace(**values)


def test_performer_follows_the_motion_and_names_the_tracker_frame():
    performer = sim_cli._performer(performer_args(seconds=2.0))
    assert performer.source.sensor_count == 12
    assert performer.seconds == pytest.approx(4.0, abs=0.02)  # 2 s still start + motion
    still = [performer.source.sample(t).position for t in (0.0, 1.0)]
    np.testing.assert_allclose(still[0], still[1], atol=1e-12)
    moving = performer.source.sample(3.5).position
    assert np.abs(moving - still[0]).max() > 0.02  # limbs move by centimetres
    held = performer.source.sample(10.0).position
    np.testing.assert_allclose(held, performer.source.sample(4.0).position, atol=1e-9)
    looped = sim_cli._performer(performer_args(seconds=2.0, loop=True)).source
    np.testing.assert_allclose(looped.sample(performer.seconds + 1.0).position, still[0],
                               atol=1e-9)
    assert "tracker_axes=+z,-x,-y tracker_origin=0,2,-0.8" in performer.describe()


def test_live_liberty_streams_the_performer(serve):
    need("liberty")
    from mocapd.drivers.device import Device, DeviceState
    from mocapd.drivers.liberty.driver import LibertyDriver

    served = serve("liberty", "--stations", "12", "--baud", "921600", "--reset-delay", "0.2",
                   "--motion", "warm_up", "--seconds", "0.5", "--duration", "60")
    path = served.path()
    info = served.read_line()
    assert "tracker_axes=+z,-x,-y tracker_origin=0,2,-0.8" in info
    assert "12 sensors in the order of placement default-12" in info
    frames: queue.Queue = queue.Queue()
    settings = dict(stations=12, char_gap=0.005, reset_wait=0.2, silence=0.05,
                    reply_wait=0.5, command_gap=0.005, filter_gap=0.005)
    device = Device(LibertyDriver("liberty", settings), {"port": path, "baudrate": 921600},
                    frames.put_nowait, watchdog_s=2.0, backoff=(0.05,))
    truth = sim_cli._performer(performer_args()).source.sample(100.0)  # the held last pose
    seen: list = []

    def held_pose() -> bool:  # the motion has ended: frames show its last pose
        while not frames.empty():
            seen.append(frames.get_nowait())
        return bool(seen) and np.abs(seen[-1].position - truth.position).max() < 1e-4

    device.start()
    try:
        assert device.wait_for_state(DeviceState.STREAMING, 60.0)
        assert wait_until(held_pose, 60.0)
    finally:
        device.stop()
    assert served.stop() == 0
    frame = seen[-1]
    assert frame.valid.all()
    np.testing.assert_allclose(frame.position, truth.position, atol=1e-4)
    dots = np.abs(np.sum(frame.orientation * truth.orientation, axis=-1))
    assert dots.min() > 1 - 1e-6


def test_can_replay_takes_the_wire_faults(serve):
    need("xsens-can")
    capture = ROOT / "mocapd" / "data" / "captures" / "xsens.log.gz"
    if not capture.is_file():
        pytest.skip("bundled Xsens capture missing")
    served = serve("xsens-can", "--replay", str(capture), "--flip-rate", "0.01",
                   "--unplug", "0.5:0.5", "--duration", "30")
    line = served.read_line()
    assert "replay of" in line
    path = line.split("serial port: ", 1)[1].split(" ", 1)[0]
    assert wait_until(lambda: not os.path.lexists(path), 60.0), "never unplugged"
    assert wait_until(lambda: os.path.exists(path), 60.0), "never replugged"
    assert served.stop() == 0
