"""``mocapd record --overwrite``: the old capture (and a CAN capture's sidecar) stays until
a recording with frames in it ends; until then the recording goes live to a partial
capture beside it, which a crash or kill leaves with what was recorded. Without
``--overwrite`` an existing capture or sidecar is refused before the device is opened."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from support import signal_when_grown

from mocapd.cli.main import main
from mocapd.drivers import registry

MINE = "what the user recorded before\n"


def _usable(model: str) -> bool:
    return model in registry.driver_classes()


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def _frames(capture: Path, tmp_path: Path, model: str) -> int:
    out = tmp_path / f"{capture.name}.jsonl"
    assert main(["decode", "--device", model, str(capture), "--jsonl", str(out),
                 "--overwrite"]) == 0
    return len(out.read_text().splitlines())


@pytest.mark.skipif(not _usable("flock"), reason="flock driver not registered")
def test_a_device_that_never_streams_leaves_the_old_capture(tmp_path, capsys):
    master, slave = os.openpty()  # a port where nothing answers
    take = tmp_path / "take.mcr"
    take.write_text(MINE)
    try:
        rc = main(["record", "--device", "flock", "--port", os.ttyname(slave), "--out",
                   str(take), "--overwrite", "--start-timeout", "0.5", "--watchdog", "0.2"])
    finally:
        os.close(slave)
        os.close(master)
    err = capsys.readouterr().err
    assert rc == 1, err
    assert take.read_text() == MINE
    assert sorted(p.name for p in tmp_path.iterdir()) == ["take.mcr"]
    assert "recording to" in err and "take.partial.mcr" in err
    assert "never streamed" in err and f"({take} kept as it was)" in err


@pytest.mark.skipif(not _usable("xsens-can"), reason="xsens-can driver not registered")
def test_an_existing_sidecar_is_refused_before_recording(tmp_path, capsys):
    take = tmp_path / "take.log"
    sidecar = tmp_path / "take.log.json"
    sidecar.write_text(MINE)
    rc = main(["record", "--device", "xsens-can", "--can-interface", "virtual",
               "--channel", "nobody", "--out", str(take), "--seconds", "0.2",
               "--start-timeout", "0.5"])
    assert rc == 2
    assert _one_error_line(capsys) == (
        f"mocapd record: error: {sidecar} exists (use --overwrite) (see mocapd record --help)")
    assert sidecar.read_text() == MINE and not take.exists()


def _record_xsens(sim_path: str, take: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "mocapd", "record", "--device", "xsens-can", "--sensors", "2",
         "--can-interface", "slcan", "--channel", sim_path, "--bitrate", "1000000",
         "--can-option", "sleep_after_open=0", "--out", str(take), "--overwrite", *extra],
        stderr=subprocess.PIPE, text=True)


@pytest.mark.skipif(not _usable("xsens-can"), reason="xsens-can driver not registered")
def test_overwrite_keeps_the_old_capture_until_the_recording_ends(tmp_path):
    from mocapd.simulators.xsens_can import XsensCanSimulator

    take, sidecar = tmp_path / "take.log", tmp_path / "take.log.json"
    take.write_text(MINE)
    sidecar.write_text(MINE)
    partial = tmp_path / "take.partial.log"
    sim = XsensCanSimulator(sensors=2).start()
    try:
        # A recording killed while it records: the old capture stays, the partial one
        # holds what was recorded (it is a capture like any, with its sidecar).
        proc = _record_xsens(sim.path, take)
        err = signal_when_grown(proc, partial, signal.SIGKILL)
        assert f"recording to {partial}; it replaces {take}" in err
        assert take.read_text() == MINE and sidecar.read_text() == MINE
        assert _frames(partial, tmp_path, "xsens-can") > 5

        # One that ends (Ctrl-C) replaces the capture and its sidecar; the killed run's
        # partial capture is kept (this one records beside it under another name).
        proc = _record_xsens(sim.path, take)
        partial_2 = tmp_path / "take.partial-2.log"
        err = signal_when_grown(proc, partial_2, signal.SIGINT)
    finally:
        sim.stop()
    assert proc.returncode == 0, err
    assert f"frames to {take}" in err
    assert json.loads(sidecar.read_text())["device_model"] == "xsens-can"
    assert _frames(take, tmp_path, "xsens-can") > 5
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.endswith(".jsonl")) == [
        "take.log", "take.log.json", "take.partial.log", "take.partial.log.json"]
