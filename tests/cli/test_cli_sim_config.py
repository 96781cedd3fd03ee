"""The daemon on a simulator without hand edits: the examples in examples/sim/ check,
`mocapd sim --print-config` prints a config a daemon runs on (its postures published, its
device streaming), `--link` gives the served port a stable path, `calibrate --simulate`
takes the simulated transmitter's pose by itself, and a flock performer out of range
warns."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import tomllib

import pytest
from support import REPO, free_port, wait_until

from mocapd.cli.main import main
from mocapd.drivers import registry

EXAMPLES = sorted(p for p in (REPO / "examples" / "sim").glob("*.toml")
                  if not p.name.endswith("-placement.toml"))
ENV = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}


def need(*models: str) -> None:
    missing = set(models) - set(registry.simulator_classes())
    if missing:
        pytest.skip(f"simulators not registered: {sorted(missing)}")


def mocapd(*argv: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "mocapd", *argv], env=ENV, text=True,
                            **kwargs)


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


WIRE_EXAMPLES = [p for p in EXAMPLES if p.stem != "hydra"]


def test_one_example_per_family():
    assert {p.stem for p in EXAMPLES} == {"flock", "fastrak", "liberty", "xsens-can", "hydra"}


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_every_example_passes_run_check(path):
    proc = subprocess.run([sys.executable, "-m", "mocapd", "run", "--check", "--config",
                           str(path)], env=ENV, text=True, capture_output=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(f"{path}: OK"), proc.stdout


PLACEMENTS = sorted((REPO / "examples").glob("**/*-placement.toml"))


@pytest.mark.parametrize("path", PLACEMENTS, ids=lambda p: p.name)
def test_run_check_on_a_placement_says_what_the_file_is(path, capsys):
    """examples/ keeps placements beside the configs: run --check on one says it is a
    placement and who takes it, not "name: unknown key"."""
    assert main(["run", "--check", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path} is a sensor placement" in err and "unknown key" not in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("path", WIRE_EXAMPLES, ids=lambda p: p.name)
def test_example_checks_and_names_the_path_its_sim_command_links(path, capsys):
    assert main(["run", "--check", "--config", str(path)]) == 0
    text = path.read_text()
    link = re.search(r"mocapd sim (\S+) .*?--link (\S+)", text, re.S)
    assert link, "the header says how to start the simulator with --link"
    model, linked = link.groups()
    device = tomllib.loads(text)["devices"][0]
    assert device["model"] == model
    assert linked in (device["link"].get("port"), device["link"].get("channel"))


def _printed_config(argv: list[str]) -> tuple[subprocess.Popen, str]:
    """A `mocapd sim ... --print-config` serving in a subprocess and the config it printed."""
    proc = mocapd("sim", *argv, "--print-config", stdout=subprocess.PIPE,
                  stderr=subprocess.PIPE)
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if line.startswith("tracker_origin") or (line.strip() == "" and
                                                 "--motion" not in argv and len(lines) > 5):
            break
    return proc, "".join(lines)


def test_a_daemon_runs_on_the_printed_config_and_publishes_postures(tmp_path):
    need("flock")
    from mocapd.protocol import Subscriber
    from mocapd.protocol.schema import PostureMessage, StatusMessage

    sim, text = _printed_config(["flock", "--motion", "warm_up", "--loop", "--ert"])
    daemon = None
    try:
        config = tmp_path / "sim.toml"
        config.write_text(text)
        parsed = tomllib.loads(text)  # the whole output is TOML: comments and tables
        assert parsed["devices"][0]["settings"] == {"birds": 12, "ert": True}
        assert parsed["agents"][0]["actions"][0]["params"]["tracker_axes"] == ["+z", "-x", "-y"]
        publish = f"tcp://127.0.0.1:{free_port()}"
        daemon = mocapd("run", "--config", str(config), "--publish", publish,
                        "--control", f"tcp://127.0.0.1:{free_port()}",
                        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        seen = {"posture": 0, "streaming": 0}
        with Subscriber(publish, topics=("posture", "status")) as sub:
            def published() -> bool:
                message = sub.recv(timeout=0.2)
                if message is None:
                    return False
                if isinstance(message.body, PostureMessage) and \
                        message.body.agent == "performer":
                    seen["posture"] += 1
                if isinstance(message.body, StatusMessage):
                    for d in message.body.devices:
                        if d.name == "flock" and d.state == "streaming" and d.frames > 0:
                            seen["streaming"] += 1
                return seen["posture"] >= 10 and seen["streaming"] >= 1

            assert wait_until(published, 90.0), (seen, daemon.poll())
    finally:
        if daemon is not None:
            stop(daemon)
        stop(sim)


def test_link_makes_a_stable_path_and_removes_it(tmp_path):
    need("flock")
    import serial

    link = tmp_path / "flock-port"
    proc = mocapd("sim", "flock", "--link", str(link), stdout=subprocess.PIPE,
                  stderr=subprocess.PIPE)
    try:
        first = proc.stdout.readline()
        second = proc.stdout.readline()
        assert first.startswith("flock: serial port: ") and f"stable path {link}" in second
        with serial.Serial(str(link), 115200, timeout=2.0) as port:
            port.write(b"B")  # POINT: the flock answers on the stable path
            assert len(port.read(12)) == 12
    finally:
        stop(proc)
    assert proc.returncode == 0 and not os.path.lexists(link)


def test_link_is_refused_without_a_wire(capsys):
    need("hydra")
    assert main(["sim", "hydra", "--link", "/tmp/nowhere", "--duration", "0.1"]) == 2
    assert "serves no wire" in capsys.readouterr().err


def test_hydra_print_config_has_the_daemon_start_the_simulator(tmp_path, capsys):
    """No wire to serve: the printed config's [devices.simulate] table has `mocapd run`
    start the double itself, and the command exits at once."""
    need("hydra")
    placement = REPO / "examples" / "hydra-trunk-placement.toml"
    assert main(["sim", "hydra", "--print-config", "--motion", "warm_up", "--loop",
                 "--placement", str(placement), "--mode-switch", "0.05"]) == 0
    out, err = capsys.readouterr()
    parsed = tomllib.loads(out)
    device = parsed["devices"][0]
    assert device["model"] == "hydra"
    assert device["simulate"]["motion"] == "warm_up" and device["simulate"]["loop"] is True
    assert device["simulate"]["mode_switch"] == 0.05
    assert device["simulate"]["placement"] == str(placement.resolve())
    assert device["settings"]["hemisphere_tracking"] is False
    assert parsed["agents"][0]["actions"][0]["params"]["devices"] == ["hydra"]
    assert "warning" not in err
    config = tmp_path / "hydra.toml"
    config.write_text(out)
    assert main(["run", "--check", "--config", str(config)]) == 0
    assert "1 simulated" in capsys.readouterr().out
    # the default placement has 12 sensors; the Hydra serves 2 of them
    assert main(["sim", "hydra", "--print-config", "--motion", "warm_up"]) == 0
    assert "2 of placement default-12's 12 sensors" in capsys.readouterr().err


def test_flock_performer_beyond_the_short_range_warns_and_suggests_ert():
    need("flock")
    for extra, warns in (([], True), (["--ert"], False)):
        proc = subprocess.run([sys.executable, "-m", "mocapd", "sim", "flock", "--motion",
                               "warm_up", "--duration", "0.1", *extra], env=ENV, text=True,
                              capture_output=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        assert ("clip" in proc.stderr and "--ert" in proc.stderr) is warns, proc.stderr


def test_a_looped_performer_returns_to_its_start_without_a_jump(monkeypatch):
    """The warm-up ends centimetres from where it began: --loop appends an eased return
    leg, so the sensors never move faster than a body at the seam (the daemon's
    plausibility stage rejected the wrap's readings each lap before)."""
    import argparse

    import numpy as np

    from mocapd.cli import sim

    def top_speed(performer) -> float:
        ts = np.arange(0.0, 2 * performer.seconds + 1.0, 1 / 250)
        pos = np.array([performer.source.sample(t).position for t in ts])
        return float(np.linalg.norm(np.diff(pos, axis=0), axis=-1).max() * 250)

    args = argparse.Namespace(motion="warm_up", seconds=4.0, loop=True, noise_mm=0.0,
                              noise_deg=0.0,
                              placement=str(REPO / "examples" / "hydra-trunk-placement.toml"))
    assert top_speed(sim._performer(args)) < 2.0  # m/s: the warm-up's own pace
    monkeypatch.setattr(sim, "closed_loop", lambda *track: track)
    assert top_speed(sim._performer(args)) > 15.0  # the seam as it was: a jump


def test_fewer_sensors_served_than_placed_warns(tmp_path):
    need("fastrak")
    proc = subprocess.run([sys.executable, "-m", "mocapd", "sim", "fastrak", "--motion",
                           "warm_up", "--duration", "0.1"], env=ENV, text=True,
                          capture_output=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "4 of placement default-12's 12 sensors are served" in proc.stderr


def _pelvis_height(stdout: str) -> float:
    return float(re.search(r"pelvis height: ([-\d.]+) m", stdout).group(1))


def test_calibrate_simulate_takes_the_simulated_transmitter_pose(tmp_path):
    need("flock")
    run = [sys.executable, "-m", "mocapd", "calibrate", "--device", "flock", "--simulate",
           "--countdown", "0"]
    by_itself = subprocess.run([*run, "--out", str(tmp_path / "a.json")], env=ENV,
                               text=True, capture_output=True, timeout=120)
    assert by_itself.returncode == 0, by_itself.stderr
    assert "the simulated transmitter has axes" not in by_itself.stderr
    typed = subprocess.run([*run, "--out", str(tmp_path / "b.json"), "--tracker-axes",
                            "+z,-x,-y", "--tracker-origin", "0,2,-0.8"], env=ENV, text=True,
                           capture_output=True, timeout=120)
    assert typed.returncode == 0, typed.stderr
    assert abs(_pelvis_height(by_itself.stdout) - _pelvis_height(typed.stdout)) < 0.01
    other = subprocess.run([*run, "--out", str(tmp_path / "c.json"), "--tracker-axes",
                            "+x,+y,+z"], env=ENV, text=True, capture_output=True, timeout=120)
    assert "the simulated transmitter has axes" in other.stderr
