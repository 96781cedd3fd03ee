"""The device CLIs: help, record from a simulator, decode of captures, CAN logs and raw
bytes through the registered drivers, and the exit codes of bad input."""

from __future__ import annotations

import argparse
import json
import re
import threading
import tomllib
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest
from support import REPO, signal_when_grown, wait_until

from mocapd.cli.main import main
from mocapd.drivers import registry

ROOT = REPO


@pytest.fixture(autouse=True)
def no_thread_left_behind():
    """Every thread a test starts (readers, simulators) has ended after it."""
    before = set(threading.enumerate())
    yield

    def extra() -> list[threading.Thread]:
        return [t for t in threading.enumerate() if t not in before and t.is_alive()]

    assert wait_until(lambda: not extra(), 30.0), \
        f"threads left running: {[t.name for t in extra()]}"


def _usable(model: str) -> bool:
    return model in registry.driver_classes()


def _lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.fixture
def declared_simulators(monkeypatch):
    """The simulators group as pyproject.toml declares it, when the installed metadata
    predates it (an editable install made before the group was added)."""
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "entry-points"].get(registry.SIMULATOR_GROUP, {})
    original = registry.entry_points

    def entry_points(group):
        found = list(original(group=group))
        if group == registry.SIMULATOR_GROUP and not found:
            found = [EntryPoint(n, v, group) for n, v in declared.items()]
        return found

    monkeypatch.setattr(registry, "entry_points", entry_points)
    registry.refresh()
    yield
    monkeypatch.undo()
    registry.refresh()


# -- help -------------------------------------------------------------------------------


@pytest.mark.parametrize(("command", "expected"), [
    ("decode", ["--device", "--jsonl", "--summary-json", "FILE", "exit codes"]),
    ("record", ["--device", "--port", "--can-interface", "--hid-path", "--out", "--seconds",
                "exit codes"]),
    ("sim", ["MODEL", "Ctrl-C", "exit codes"]),
])
def test_help_is_complete(command, expected, capsys, declared_simulators):
    with pytest.raises(SystemExit) as exit_:
        main([command, "--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    for word in expected:
        assert word in text
    for model in registry.driver_classes():
        # Without --device no model's options are listed, only how to see them.
        assert f"{model} options (--device {model})" not in text
    if command != "sim":
        assert f"mocapd {command} --device MODEL --help lists them" in text


@pytest.mark.parametrize("command", ["decode", "record", "calibrate"])
def test_help_with_a_device_lists_that_models_options_only(command, capsys):
    models = sorted(registry.driver_classes())
    if len(models) < 2:
        pytest.skip("needs two drivers")
    with pytest.raises(SystemExit):
        main([command, "--help"])
    own_flags = set(re.findall(r"--[a-z][a-z0-9-]*", capsys.readouterr().out))
    for model in models:
        with pytest.raises(SystemExit) as exit_:
            main([command, "--device", model, "--help"])
        assert exit_.value.code == 0
        text = capsys.readouterr().out
        assert f"{model} options (--device {model})" in text
        others = [m for m in models if f"{m} options (--device {m})" in text and m != model]
        assert not others, f"{command} --device {model} --help lists {others}"
        # The usage line names the model's options as one word, not each of them (they
        # are listed below it once); the command's own options stay in it.
        usage = text.split("\n\n", 1)[0]
        assert f"--device MODEL [{model} options]" in usage, usage
        probe = argparse.ArgumentParser(add_help=False)
        registry.driver_classes()[model].add_arguments(probe)
        model_flags = {f for f in probe._option_string_actions if f.startswith("--")}
        listed = sorted(f for f in model_flags - own_flags
                        if f"[{f} " in usage or f"[{f}]" in usage)
        assert not listed, f"{command} --device {model} --help's usage lists {listed}"


def test_sim_model_help_lists_its_options(capsys, declared_simulators):
    usable = registry.simulator_classes()
    if not usable:
        pytest.skip("no simulator importable yet")
    model = sorted(usable)[0]
    with pytest.raises(SystemExit) as exit_:
        main(["sim", model, "--help"])
    assert exit_.value.code == 0
    assert "--duration" in capsys.readouterr().out


# -- record and decode, end to end -------------------------------------------------------


@pytest.fixture(scope="module")
def fastrak_capture(tmp_path_factory):
    """A FASTRAK session recorded by ``mocapd record`` from the simulator (once)."""
    if not _usable("fastrak"):
        pytest.skip("fastrak driver not registered yet")
    from mocapd.simulators.fastrak import FastrakSimulator

    capture = tmp_path_factory.mktemp("fastrak") / "fastrak.mcr"
    sim = FastrakSimulator(reset_delay_s=0.2).start()
    try:
        rc = main(["record", "--device", "fastrak", "--port", sim.path, "--out", str(capture),
                   "--seconds", "0.6", "--char-gap", "0.05", "--reset-wait", "0.2",
                   "--start-timeout", "20"])
    finally:
        sim.stop()
    assert rc == 0
    return capture


def test_record_fastrak_then_decode_capture_and_raw_bytes(fastrak_capture, tmp_path, capsys):
    from mocapd.drivers.capture import Direction, RecordType, open_capture

    capture = fastrak_capture
    out = tmp_path / "frames.jsonl"
    summary = tmp_path / "summary.json"
    assert main(["decode", "--device", "fastrak", str(capture), "--jsonl", str(out),
                 "--summary-json", str(summary)]) == 0
    frames = _lines(out)
    assert len(frames) >= 10
    assert [f["sequence"] for f in frames] == list(range(len(frames)))
    assert all(len(f["position"]) == 4 and all(f["valid"]) for f in frames)
    # Positions of the simulator's static pose, in metres.
    assert frames[0]["position"][0] == pytest.approx([0.3, 0.1, 0.2], abs=1e-4)
    facts = json.loads(summary.read_text())
    assert facts["frames"] == len(frames) and facts["input"] == "capture"
    err = capsys.readouterr().err
    assert f"{len(frames)} frames" in err and "faults:" in err

    # The same stream as a raw byte file (what a terminal program would save).
    raw = tmp_path / "fastrak.bin"
    raw.write_bytes(b"".join(r.payload for r in open_capture(capture)
                             if r.type is RecordType.SERIAL
                             and r.direction is Direction.DEVICE_TO_HOST))
    raw_out = tmp_path / "raw.jsonl"
    assert main(["decode", "--device", "fastrak", str(raw), "--jsonl", str(raw_out)]) == 0
    raw_frames = _lines(raw_out)
    assert len(raw_frames) == len(frames)
    assert [f["position"] for f in raw_frames] == [f["position"] for f in frames]
    assert all(f["received_ns"] == 0 for f in raw_frames)


@pytest.mark.skipif(not _usable("xsens-can"), reason="xsens-can driver not registered yet")
def test_record_xsens_over_slcan_then_decode_can_log(tmp_path):
    from mocapd.simulators.xsens_can import XsensCanSimulator

    capture = tmp_path / "xsens.log"
    sim = XsensCanSimulator(sensors=3).start()
    try:
        rc = main(["record", "--device", "xsens-can", "--sensors", "3",
                   "--can-interface", "slcan", "--channel", sim.path, "--bitrate", "1000000",
                   "--can-option", "sleep_after_open=0", "--out", str(capture),
                   "--seconds", "0.3", "--start-timeout", "10"])
    finally:
        sim.stop()
    assert rc == 0
    out = tmp_path / "xsens.jsonl"
    # The sensor count comes from the capture's sidecar header.
    assert main(["decode", "--device", "xsens-can", str(capture), "--jsonl", str(out)]) == 0
    frames = _lines(out)
    assert len(frames) >= 10
    assert all(len(f["orientation"]) == 3 for f in frames)
    assert frames[0]["position"] is None


@pytest.mark.skipif(not _usable("flock"), reason="flock driver not registered yet")
def test_decode_raw_garbage_counts_faults_and_fails(tmp_path, capsys):
    raw = tmp_path / "noise.bin"
    raw.write_bytes(bytes(range(0, 128)) * 20)  # no byte with the phasing bit: no record
    summary = tmp_path / "s.json"
    rc = main(["decode", "--device", "flock", str(raw), "--jsonl", str(tmp_path / "o.jsonl"),
               "--summary-json", str(summary)])
    assert rc == 1
    facts = json.loads(summary.read_text())
    assert facts["frames"] == 0 and sum(facts["faults"].values()) > 0
    assert "0 frames" in capsys.readouterr().err


# -- bad input and usage ---------------------------------------------------------------


def _first_usable() -> str:
    usable = registry.driver_classes()
    if not usable:
        pytest.skip("no driver registered yet")
    return sorted(usable)[0]


def test_decode_missing_file_is_exit_2(tmp_path, capsys):
    model = _first_usable()
    rc = main(["decode", "--device", model, str(tmp_path / "nope.mcr"), "--jsonl", "-"])
    assert rc == 2
    assert "no such file" in capsys.readouterr().err


def test_decode_option_of_another_model_is_exit_2(tmp_path, capsys):
    if not (_usable("flock") and _usable("fastrak")):
        pytest.skip("needs flock and fastrak drivers")
    raw = tmp_path / "x.bin"
    raw.write_bytes(b"0")
    with pytest.raises(SystemExit) as exit_:
        main(["decode", "--device", "fastrak", "--birds", "3", str(raw), "--jsonl", "-"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "--birds is an option of --device flock, not of --device fastrak" in err
    assert len(err.strip().splitlines()) == 1


def test_decode_damaged_capture_header_is_exit_2(tmp_path, capsys):
    model = _first_usable()
    bad = tmp_path / "bad.mcr"
    bad.write_bytes(b"MOCAPD-CAPTURE 1\n" + b"\x01\x00\x00\x00garbage")
    rc = main(["decode", "--device", model, str(bad), "--jsonl", "-"])
    assert rc == 2
    assert "bad.mcr" in capsys.readouterr().err


def test_decode_capture_of_another_model_is_exit_2(tmp_path, capsys):
    if not (_usable("flock") and _usable("fastrak")):
        pytest.skip("needs flock and fastrak drivers")
    from mocapd.drivers.capture import CaptureHeader, CaptureWriter

    path = tmp_path / "flock.mcr"
    with CaptureWriter(path, CaptureHeader.new("flock", "serial", {})):
        pass
    rc = main(["decode", "--device", "fastrak", str(path), "--jsonl", "-"])
    assert rc == 2
    assert "capture of device 'flock'" in capsys.readouterr().err


@pytest.mark.parametrize(("model", "name", "content", "reason"), [
    ("xsens-can", "notes.log", b"my notes\n", "not a candump log"),
    ("hydra", "port.bin", b"\x00" * 64, "not a hid capture"),
    ("flock", "bus.log", b"(1700000000.000100) can0 121#01\n", "a can capture; flock is a "
                                                                  "serial device"),
    ("flock", "empty.mcr", b"", "empty file"),
])
def test_decode_input_it_cannot_read_is_one_line_and_exit_2(tmp_path, capsys, model, name,
                                                            content, reason):
    if not _usable(model):
        pytest.skip(f"needs the {model} driver")
    path = tmp_path / name
    path.write_bytes(content)
    assert main(["decode", "--device", model, str(path), "--jsonl", "-"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and str(path) in err and reason in err


def test_sim_replay_of_raw_bytes_is_refused(tmp_path, capsys):
    raw = tmp_path / "port.bin"
    raw.write_bytes(b"\x00" * 64)
    assert main(["sim", "flock", "--replay", str(raw), "--duration", "0.1"]) == 2
    assert "not a capture" in capsys.readouterr().err


def test_decode_unknown_model_is_a_usage_error(tmp_path):
    with pytest.raises(SystemExit) as exit_:
        main(["decode", "--device", "no-such-tracker", "x", "--jsonl", "-"])
    assert exit_.value.code == 2


def test_record_usage_errors(tmp_path, capsys):
    model = next((m for m, c in registry.driver_classes().items()
                  if c.transport_kind == "serial"), None)
    if model is None:
        pytest.skip("no serial driver registered yet")
    out = tmp_path / "x.mcr"
    assert main(["record", "--device", model, "--out", str(out)]) == 2
    assert "needs --port" in capsys.readouterr().err
    out.write_bytes(b"")
    assert main(["record", "--device", model, "--port", "loop://", "--out", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err


def test_record_missing_port_fails_without_waiting(tmp_path, capsys):
    model = next((m for m, c in registry.driver_classes().items()
                  if c.transport_kind == "serial"), None)
    if model is None:
        pytest.skip("no serial driver registered yet")
    rc = main(["record", "--device", model, "--port", str(tmp_path / "ttyUSB9"),
               "--out", str(tmp_path / "x.mcr"), "--start-timeout", "0.3"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "no such port" in err and "never streamed" not in err


# -- sim ----------------------------------------------------------------------------------


def test_sim_serves_and_prints_where_to_connect(capsys, declared_simulators):
    if "flock" not in registry.simulator_classes():
        pytest.skip("flock simulator not importable yet")
    assert main(["sim", "flock", "--birds", "2", "--duration", "0.2"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("flock: serial port: /")


def test_sim_unavailable_model_is_exit_1(monkeypatch, capsys):
    eps = [EntryPoint("ghost", "mocapd.simulators.no_such_sim:Ghost", registry.SIMULATOR_GROUP)]
    monkeypatch.setattr(registry, "entry_points",
                        lambda group: eps if group == registry.SIMULATOR_GROUP else [])
    registry.refresh()
    try:
        assert main(["sim", "ghost"]) == 1
        assert "unavailable" in capsys.readouterr().err
    finally:
        monkeypatch.undo()
        registry.refresh()


def test_sim_replays_a_capture(fastrak_capture, capsys, declared_simulators):
    if "fastrak" not in registry.simulator_classes():
        pytest.skip("fastrak simulator not importable yet")
    assert main(["sim", "fastrak", "--replay", str(fastrak_capture), "--speed", "inf",
                 "--drop-rate", "0.01", "--duration", "0.2"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("fastrak: serial port: /") and "replay of" in out


def test_sim_replay_refuses_another_models_capture(fastrak_capture, capsys,
                                                   declared_simulators):
    if "flock" not in registry.simulator_classes():
        pytest.skip("flock simulator not importable yet")
    assert main(["sim", "flock", "--replay", str(fastrak_capture), "--duration", "0.1"]) == 2
    assert "a capture of 'fastrak'" in capsys.readouterr().err


def test_sim_bad_fault_options_are_usage_errors(tmp_path, capsys, declared_simulators):
    if "flock" not in registry.simulator_classes():
        pytest.skip("flock simulator not importable yet")
    assert main(["sim", "flock", "--stall", "1", "--replay", str(tmp_path / "x.mcr")]) == 2
    assert "AT:SECONDS" in capsys.readouterr().err
    assert main(["sim", "flock", "--unplug", "soon", "--duration", "0.1"]) == 2
    assert "AT:SECONDS" in capsys.readouterr().err
    assert main(["sim", "flock", "--replay", str(tmp_path / "x.mcr")]) == 2
    assert "no such file" in capsys.readouterr().err


@pytest.mark.skipif(not _usable("hydra"), reason="hydra driver not registered yet")
def test_decode_hid_capture_of_a_hydra(tmp_path):
    import threading

    from mocapd.drivers.capture import CaptureHeader, HidKind, open_capture, recording_wrapper
    from mocapd.drivers.device import Device
    from mocapd.simulators.hydra import HydraSimulator

    cls = registry.get_driver("hydra")
    settings: dict = {}
    sim = HydraSimulator(mode_switch_s=0.05).start()
    capture = tmp_path / "hydra.mcr"
    recorder = recording_wrapper(capture, CaptureHeader.new("hydra", "hid", settings))
    got = threading.Event()
    count = {"n": 0}

    def on_frame(frame):
        count["n"] += 1
        if count["n"] >= 50:
            got.set()

    device = Device(cls("hydra", settings), {"path": sim.data_path, "hid_module": sim.hid},
                    on_frame, link_wrapper=recorder)
    device.start()
    try:
        assert got.wait(5.0)
    finally:
        device.stop(2.0)
        recorder.close()
        sim.stop()
    reports = [r for r in open_capture(capture) if r.kind is HidKind.INPUT]
    out = tmp_path / "hydra.jsonl"
    assert main(["decode", "--device", "hydra", str(capture), "--jsonl", str(out)]) == 0
    frames = _lines(out)
    assert len(frames) == sum(len(r.payload) == 52 for r in reports) >= 50
    assert all(len(f["position"]) == 2 for f in frames)


@pytest.mark.skipif(not _usable("xsens-can"), reason="xsens-can driver not registered yet")
def test_record_stops_cleanly_on_ctrl_c(tmp_path):
    import signal
    import subprocess
    import sys

    from mocapd.simulators.xsens_can import XsensCanSimulator

    capture = tmp_path / "xsens.log"
    sim = XsensCanSimulator(sensors=2).start()
    proc = subprocess.Popen(
        [sys.executable, "-m", "mocapd", "record", "--device", "xsens-can", "--sensors", "2",
         "--can-interface", "slcan", "--channel", sim.path, "--bitrate", "1000000",
         "--can-option", "sleep_after_open=0", "--out", str(capture)],
        stderr=subprocess.PIPE, text=True)
    try:
        err = signal_when_grown(proc, capture, signal.SIGINT)  # the recording grows
    finally:
        sim.stop()
    assert proc.returncode == 0, err
    assert "interrupted" in err
    out = tmp_path / "x.jsonl"
    assert main(["decode", "--device", "xsens-can", str(capture), "--jsonl", str(out)]) == 0
    assert len(_lines(out)) > 5


def test_a_flag_two_models_share_is_read_by_the_chosen_model(tmp_path, capsys):
    if not (_usable("flock") and _usable("fastrak")):
        pytest.skip("needs flock and fastrak drivers")
    raw = tmp_path / "x.bin"
    raw.write_bytes(bytes(64))
    summary = tmp_path / "s.json"
    # --format means a record format to a Flock and binary/ascii to a FASTRAK.
    rc = main(["decode", "--device", "flock", "--format", "pos-quat", "--birds", "2",
               str(raw), "--jsonl", str(tmp_path / "o.jsonl"), "--summary-json", str(summary)])
    assert rc == 1 and json.loads(summary.read_text())["frames"] == 0  # zeros: no record
    rc = main(["decode", "--device", "fastrak", "--format", "pos-quat", str(raw), "--jsonl", "-"])
    assert rc == 2
    assert "invalid choice: 'pos-quat'" in capsys.readouterr().err


def test_link_settings_from_options_and_model_settings():
    import argparse

    from mocapd.cli.record import link_settings

    ns = argparse.Namespace
    assert link_settings("serial", ns(port="/dev/ttyUSB0"), {"baudrate": 38400}) == {
        "port": "/dev/ttyUSB0", "baudrate": 38400}
    assert link_settings("serial", ns(port="loop://", baudrate=9600), {}) == {
        "port": "loop://", "baudrate": 9600}
    can_link = link_settings("can", ns(can_interface="slcan", channel="/dev/ttyACM0",
                                       can_option=["sleep_after_open=0", "rtscts=True"]),
                             {"bitrate": 1_000_000})
    assert can_link == {"interface": "slcan", "channel": "/dev/ttyACM0", "bitrate": 1_000_000,
                        "sleep_after_open": 0, "rtscts": True}
    assert link_settings("hid", ns(hid_id="1532:0300"), {}) == {
        "vendor_id": 0x1532, "product_id": 0x0300}
    assert link_settings("hid", ns(), {"vid": 0x1532, "pid": 0x0300}) == {
        "vendor_id": 0x1532, "product_id": 0x0300}
    for kind, args, text in (("serial", ns(), "needs --port"),
                             ("can", ns(can_option=[]), "needs --can-interface"),
                             ("can", ns(can_interface="x", can_option=["novalue"]), "KEY=VALUE"),
                             ("hid", ns(hid_id="zz"), "VID:PID"),
                             ("hid", ns(), "needs --hid-path")):
        with pytest.raises(ValueError, match=text):
            link_settings(kind, args, {})
