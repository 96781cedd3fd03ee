"""One-shot device commands on a missing or busy port fail at once (exit 1, one line with
the serial ports present); record stops cleanly on SIGTERM; decode says why it may have
decoded nothing."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from mocapd.cli.main import main
from mocapd.drivers import registry


def need(model: str) -> None:
    if model not in registry.driver_classes():
        pytest.skip(f"{model} driver not registered")


def one_line(err: str) -> str:
    lines = [line for line in err.strip().splitlines() if line]
    assert len(lines) == 1, err
    return lines[0]


def test_record_on_a_missing_port_fails_at_once_listing_the_ports(tmp_path, capsys):
    need("fastrak")
    out = tmp_path / "x.mcr"
    t0 = time.monotonic()
    rc = main(["record", "--device", "fastrak", "--port", str(tmp_path / "ttyUSB9"),
               "--out", str(out)])  # no --start-timeout: it must not wait for the port
    assert rc == 1
    line = one_line(capsys.readouterr().err)
    assert line.startswith("mocapd record: error: ") and "ttyUSB9: no such port" in line
    assert "serial port" in line.split("no such port", 1)[1]  # the ports present, or none
    assert not out.exists()
    assert time.monotonic() - t0 < 30  # a generous bound: it is not the retry loop


def test_calibrate_on_a_missing_port_fails_at_once(tmp_path, capsys):
    need("flock")
    rc = main(["calibrate", "--device", "flock", "--port", str(tmp_path / "ttyUSB9"),
               "--out", str(tmp_path / "c.json"), "--countdown", "0"])
    assert rc == 1
    assert "no such port" in one_line(capsys.readouterr().err)
    assert not (tmp_path / "c.json").exists()


def test_record_on_a_busy_port_fails_at_once(tmp_path, capsys):
    need("fastrak")
    import serial

    from mocapd.simulators.fastrak import FastrakSimulator

    sim = FastrakSimulator(reset_delay_s=0.2).start()
    holder = serial.Serial(sim.path, exclusive=True)  # another program has the port
    try:
        rc = main(["record", "--device", "fastrak", "--port", sim.path,
                   "--out", str(tmp_path / "x.mcr")])
    finally:
        holder.close()
        sim.stop()
    assert rc == 1
    line = one_line(capsys.readouterr().err)
    assert "port busy" in line and "serial port" in line
    assert not (tmp_path / "x.mcr").exists()


def test_sigterm_ends_a_recording_with_the_device_at_rest_and_the_file_whole(tmp_path):
    need("fastrak")
    from mocapd.drivers.capture import Direction, RecordType, open_capture
    from mocapd.simulators.fastrak import FastrakSimulator

    out = tmp_path / "take.mcr"
    sim = FastrakSimulator(reset_delay_s=0.2).start()
    proc = subprocess.Popen(
        [sys.executable, "-m", "mocapd", "record", "--device", "fastrak", "--port", sim.path,
         "--out", str(out), "--char-gap", "0.05", "--reset-wait", "0.2",
         "--start-timeout", "60"],
        stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    seen: list[str] = []
    try:
        for line in proc.stderr:
            seen.append(line)
            if line.startswith("recording fastrak: streaming"):
                break
        assert seen and seen[-1].startswith("recording fastrak: streaming"), seen
        proc.send_signal(signal.SIGTERM)
        rest = proc.communicate(timeout=60)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sim.stop()
    assert proc.returncode == 0, "".join(seen) + rest
    assert "frames to" in rest and "interrupted" in rest
    reader = open_capture(out, strict=True)
    records = list(reader)
    assert reader.problem is None
    host = [r.payload for r in records
            if r.type is RecordType.SERIAL and r.direction is Direction.HOST_TO_DEVICE]
    from mocapd.drivers.fastrak.driver import FastrakDriver

    assert host[-1] == FastrakDriver("f", {}).stop_command  # put to rest, last thing said


def test_decode_of_nothing_decodable_says_why(tmp_path, capsys):
    need("flock")
    raw = tmp_path / "noise.bin"
    raw.write_bytes(bytes(range(0, 128)) * 20)
    assert main(["decode", "--device", "flock", str(raw), "--jsonl", os.devnull]) == 1
    err = capsys.readouterr().err
    assert "0 frames" in err
    assert "may not match" in err and "--birds" in err and "--format" in err


def test_decode_refuses_a_port_for_a_file(capsys):
    need("flock")
    if not os.path.exists("/dev/null"):
        pytest.skip("no /dev/null")
    assert main(["decode", "--device", "flock", "/dev/null", "--jsonl", os.devnull]) == 2
    assert "is a device, not a file" in one_line(capsys.readouterr().err)
