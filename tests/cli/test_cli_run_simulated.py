"""`mocapd run` on simulated devices: a device marked `simulate` runs on an in-process
simulator the CLI starts and connects through the device's link (a pty for a serial
device, a simulated SLCAN adapter's pty for CAN, the HID double for the Hydra), so
`mocapd run -c examples/sim/hydra.toml` needs nothing else running; the `simulate`
table's errors are located like every config error."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from support import REPO, free_port, wait_until

from mocapd.cli.main import main
from mocapd.cli.simulated import start_simulated
from mocapd.daemon.config import load_config, parse_config
from mocapd.drivers import registry
from mocapd.tomlsource import TomlError

ENV = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
FAMILIES = ("flock", "fastrak", "liberty", "xsens-can", "hydra")


def need(*models: str) -> None:
    missing = set(models) - set(registry.simulator_classes())
    if missing:
        pytest.skip(f"simulators not registered: {sorted(missing)}")


def _run_daemon(config, publish: str, control: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "mocapd", "run", "-c", str(config),
                             "--publish", publish, "--control", control], env=ENV,
                            text=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _interrupt(proc: subprocess.Popen) -> tuple[int, str]:
    """SIGINT, then the exit code and stderr (killed after a generous deadline)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        return -9, err
    return proc.returncode, err


class _Watch:
    """Postures of one agent and the status of one device, from a Subscriber."""

    def __init__(self, sub, agent: str, device: str) -> None:
        self.sub, self.agent, self.device = sub, agent, device
        self.postures = 0
        self.streaming = False
        self.live_weight = 0.0
        self.gm = None

    def poll(self) -> None:
        from mocapd.protocol.schema import PostureMessage, StatusMessage

        message = self.sub.recv(timeout=0.2)
        if message is None:
            return
        body = message.body
        if isinstance(body, PostureMessage) and body.agent == self.agent:
            self.postures += 1
            self.gm = np.asarray(body.gm_position, dtype=float)
            self.live_weight = max((a.weight for a in body.actions if a.name == "live"),
                                   default=0.0)
        elif isinstance(body, StatusMessage):
            self.streaming |= any(d.name == self.device and d.state == "streaming"
                                  and d.frames > 0 for d in body.devices)


def _serve_and_track(config, device: str) -> _Watch:
    """The daemon on ``config`` publishes postures, its device streams, a calibration
    brings the live action in, and SIGINT stops it cleanly."""
    from mocapd.protocol import ControlClient, ControlError, Subscriber

    publish = f"tcp://127.0.0.1:{free_port()}"
    control = f"tcp://127.0.0.1:{free_port()}"
    proc = _run_daemon(config, publish, control)
    try:
        with Subscriber(publish, topics=("posture", "status")) as sub:
            watch = _Watch(sub, "performer", device)

            def streaming_and_publishing() -> bool:
                watch.poll()
                return watch.postures >= 10 and watch.streaming

            assert wait_until(streaming_and_publishing, 60.0), (
                watch.postures, watch.streaming, proc.poll())
            def tracking() -> bool:
                watch.poll()
                return watch.live_weight > 0.5

            # The warm-up's first 2 s are the still reference posture and the loop repeats
            # it every 20 s; the calibrator waits for it, and is asked again in case a
            # busy machine broke one still phase. The deadlines stay inside the test's
            # timeout so a failure says where it stood.
            deadline = time.monotonic() + 150.0
            tracked = False
            with ControlClient(control) as ctl:
                while not tracked and time.monotonic() < deadline:
                    # (refused while one still runs, or failed: asked again)
                    with contextlib.suppress(ControlError):
                        ctl.calibrate("performer")
                    tracked = wait_until(tracking, 25.0)
            assert tracked, (watch.live_weight, proc.poll())
    finally:
        code, err = _interrupt(proc)
    assert code == 0, err
    assert "Traceback" not in err, err
    assert f"device {device} on a simulated" in err, err
    return watch


@pytest.mark.timeout(300)
def test_run_on_the_hydra_example_publishes_and_stops_on_sigint():
    need("hydra")
    watch = _serve_and_track(REPO / "examples" / "sim" / "hydra.toml", "hydra")
    # the performer stands at the world origin, its pelvis about 1 m up: not mirrored
    assert watch.gm is not None and np.linalg.norm(watch.gm[[0, 2]]) < 0.5, watch.gm


@pytest.mark.timeout(300)
def test_run_on_a_simulated_can_bus_through_the_slcan_pty(tmp_path):
    need("xsens-can")
    config = tmp_path / "xsens.toml"
    config.write_text(textwrap.dedent("""
        [[devices]]
        name = "bus"
        model = "xsens-can"
        [devices.settings]
        sensors = 12
        [devices.simulate]
        motion = "warm_up"
        loop = true

        [[agents]]
        name = "performer"
        [[agents.actions]]
        kind = "live-mocap"
        name = "live"
        start = true
        [agents.actions.params]
        devices = ["bus"]
        placement = "default-12"
        tracker_axes = ["+z", "-x", "-y"]
        tracker_origin = [0.0, 2.0, -0.8]
        """))
    _serve_and_track(config, "bus")


@pytest.mark.parametrize("model", FAMILIES)
def test_simulate_true_connects_every_family(model, tmp_path):
    """`simulate = true` alone: the simulator starts, the device's link names what it
    serves, and stopping removes it."""
    need(model)
    config = tmp_path / "rig.toml"
    config.write_text(f'[[devices]]\nname = "d"\nmodel = "{model}"\nsimulate = true\n')
    parsed = load_config(config)
    kind = registry.get_driver(model).transport_kind
    with start_simulated(parsed) as simulated:
        (entry,) = simulated.started
        link = parsed.devices[0].link
        if kind == "serial":
            assert os.path.exists(link["port"]) and link["port"] == entry.connection
        elif kind == "can":
            assert link["interface"] == "slcan" and os.path.exists(link["channel"])
            assert link["sleep_after_open"] == 0
        else:
            assert link["hid_module"] is entry.sim.hid
            assert entry.sim.hid.enumerate(link["vendor_id"], link["product_id"])
    assert not simulated.started
    if kind in ("serial", "can"):
        assert not os.path.exists(link.get("port") or link["channel"])


def test_the_simulator_follows_the_device_settings(tmp_path):
    need("flock", "xsens-can")
    config = tmp_path / "rig.toml"
    config.write_text(textwrap.dedent("""
        [[devices]]
        name = "f"
        model = "flock"
        simulate = true
        [devices.settings]
        birds = 3
        ert = true
        [[devices]]
        name = "x"
        model = "xsens-can"
        [devices.settings]
        sensors = 5
        base_id = 0x200
        [devices.simulate]
        sensors = 4          # the table wins over the setting
        """))
    parsed = load_config(config)
    with start_simulated(parsed) as simulated:
        flock, xsens = (e.sim for e in simulated.started)
        assert flock.device.birds == 3 and flock.device.ert is True
        assert len(xsens.nodes) == 4


def test_a_placement_file_is_read_next_to_the_config(tmp_path):
    need("hydra")
    placement = (REPO / "examples" / "hydra-trunk-placement.toml").read_text()
    (tmp_path / "two.toml").write_text(placement)
    config = tmp_path / "rig.toml"
    config.write_text('[[devices]]\nname = "h"\nmodel = "hydra"\n[devices.simulate]\n'
                      'motion = "warm_up"\nplacement = "two.toml"\n')
    with start_simulated(load_config(config)) as simulated:
        (entry,) = simulated.started
        assert entry.warnings == []  # 2 sensors placed, 2 served
        assert entry.sim.base.source.sensor_count == 2


@pytest.mark.parametrize("table, line, key, words", [
    ('birds = "many"', 6, "devices[0].simulate.birds", "bad value 'many' for --birds"),
    ("ert = 1", 6, "devices[0].simulate.ert", "must be true or false"),
    ("duration = 3", 6, "devices[0].simulate.duration", "not an option of a simulated"),
    ("wobble = 3", 6, "devices[0].simulate.wobble", "not an option of the flock simulator"),
    ('motion = "warm_up"\nreplay = "x.mcr"', 5, "devices[0].simulate",
     "--motion and --replay exclude each other"),
])
def test_a_bad_simulate_table_is_a_located_config_error(tmp_path, capsys, table, line, key,
                                                        words):
    need("flock")
    config = tmp_path / "rig.toml"
    config.write_text(f'[[devices]]\nname = "f"\nmodel = "flock"\n\n[devices.simulate]\n'
                      f"{table}\n")
    assert main(["run", "--check", "-c", str(config)]) == 2
    err = capsys.readouterr().err
    assert f"{config}:{line}: {key}: " in err and words in err, err
    assert len(err.strip().splitlines()) == 1, err


def test_simulate_must_be_true_false_or_a_table():
    with pytest.raises(TomlError, match=r"<string>:4: devices\[0\]\.simulate: must be true"):
        parse_config('[[devices]]\nname = "f"\nmodel = "flock"\nsimulate = 3\n')
    plain = parse_config('[[devices]]\nname = "f"\nmodel = "flock"\nsimulate = false\n'
                         '[devices.link]\nport = "/dev/ttyUSB0"\n')
    assert plain.devices[0].simulate is None
    with pytest.raises(TomlError, match="port: missing"):
        parse_config('[[devices]]\nname = "f"\nmodel = "flock"\n')  # real: needs its port
