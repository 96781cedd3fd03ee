"""The files commands write: an existing one is kept unless ``--overwrite`` (one line,
exit 2, before any long work), a missing folder is told the same way, and a file appears
whole or not at all (written beside it, then ``os.replace``)."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from importlib import resources
from pathlib import Path

import pytest

from mocapd.cli import decode as decode_cli
from mocapd.cli._common import new_output_problem, replaced_whole, write_text_whole
from mocapd.cli.main import main

CAPTURES = resources.files("mocapd.data") / "captures"
FLOCK = str(CAPTURES / "flock.mcr.gz")
MINE = "what the user wrote\n"


def one_error_line(capsys, code: int = 2) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    if code == 2:
        assert err.endswith("--help)"), err
    return err


def leftovers(folder: Path) -> list[str]:
    """Files a write left beside its output (parts of an unfinished write)."""
    return sorted(p.name for p in folder.iterdir() if ".part" in p.name)


# -- the helpers ---------------------------------------------------------------------------


def test_replaced_whole_keeps_the_old_file_when_the_write_fails(tmp_path):
    out = tmp_path / "fig.png"
    out.write_text(MINE)
    with pytest.raises(RuntimeError), replaced_whole(out) as part:
        assert part.parent == tmp_path and part.suffix == ".png" and part != out
        part.write_text("half a fig")
        raise RuntimeError("crash in the middle")
    assert out.read_text() == MINE and leftovers(tmp_path) == []
    with pytest.raises(KeyboardInterrupt), replaced_whole(out) as part:
        raise KeyboardInterrupt
    assert out.read_text() == MINE and leftovers(tmp_path) == []


def test_replaced_whole_replaces_keeping_the_mode_and_the_suffix(tmp_path):
    out = tmp_path / "take.mcr.gz"
    out.write_text(MINE)
    os.chmod(out, 0o640)
    with replaced_whole(out) as part:
        assert part.name.endswith(".mcr.gz")
        part.write_text("new")
    assert out.read_text() == "new" and stat.S_IMODE(out.stat().st_mode) == 0o640
    assert leftovers(tmp_path) == []


def test_replaced_whole_of_a_new_file_has_the_umasks_mode(tmp_path):
    old = os.umask(0o027)
    try:
        write_text_whole(tmp_path / "s.json", "{}")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "s.json").stat().st_mode) == 0o640


def test_replaced_whole_writes_through_a_symlink(tmp_path):
    real = tmp_path / "real.json"
    real.write_text(MINE)
    link = tmp_path / "link.json"
    link.symlink_to(real)
    write_text_whole(link, "new")
    assert link.is_symlink() and real.read_text() == "new"


def test_new_output_problem_names_each_case(tmp_path):
    (tmp_path / "there").write_text(MINE)
    assert new_output_problem(tmp_path / "there", False) == \
        f"{tmp_path / 'there'} exists (use --overwrite)"
    assert new_output_problem(tmp_path / "there", True) is None
    assert new_output_problem(tmp_path, True) == f"{tmp_path} is a folder"
    assert "no folder" in new_output_problem(tmp_path / "no" / "x.json", True)
    assert new_output_problem(tmp_path / "new.json", False) is None


# -- eval-mocap ----------------------------------------------------------------------------


@pytest.fixture
def no_evaluation(monkeypatch):
    """The evaluation (the long work) fails the test if it is started."""
    from mocapd.evaluation import ground_truth

    def never(*args, **kwargs):
        raise AssertionError("the motion was played before the outputs were checked")

    monkeypatch.setattr(ground_truth, "evaluate", never)


@pytest.mark.parametrize("option", ["--json", "--plot"])
def test_eval_mocap_keeps_an_existing_output(tmp_path, capsys, no_evaluation, option):
    out = tmp_path / ("err.png" if option == "--plot" else "err.json")
    out.write_text(MINE)
    assert main(["eval-mocap", "--seconds", "60", option, str(out)]) == 2
    err = one_error_line(capsys)
    assert err == (f"mocapd eval-mocap: error: {option}: {out} exists (use --overwrite) "
                   "(see mocapd eval-mocap --help)")
    assert out.read_text() == MINE


@pytest.mark.parametrize("option", ["--json", "--plot"])
def test_eval_mocap_tells_a_missing_folder_first(tmp_path, capsys, no_evaluation, option):
    out = tmp_path / "no" / ("err.png" if option == "--plot" else "err.json")
    assert main(["eval-mocap", "--seconds", "60", option, str(out)]) == 2
    assert f"{option}: no folder" in one_error_line(capsys)


def test_eval_mocap_overwrite_replaces_both(tmp_path):
    pytest.importorskip("matplotlib", reason="--plot needs matplotlib")
    json_out, plot = tmp_path / "err.json", tmp_path / "err.png"
    json_out.write_text(MINE)
    plot.write_text(MINE)
    assert main(["eval-mocap", "--device", "flock", "--seconds", "0.5", "--json",
                 str(json_out), "--plot", str(plot), "--overwrite"]) == 0
    assert json.loads(json_out.read_text())["family"] == "flock"
    assert plot.read_bytes().startswith(b"\x89PNG")
    assert leftovers(tmp_path) == []


# -- decode --------------------------------------------------------------------------------


@pytest.mark.parametrize("option", ["--jsonl", "--summary-json"])
def test_decode_keeps_an_existing_output(tmp_path, capsys, option):
    outs = {"--jsonl": tmp_path / "f.jsonl", "--summary-json": tmp_path / "s.json"}
    outs[option].write_text(MINE)
    argv = ["decode", "--device", "flock", FLOCK, "--jsonl", str(outs["--jsonl"]),
            "--summary-json", str(outs["--summary-json"])]
    assert main(argv) == 2
    err = one_error_line(capsys)
    assert f"{option}: {outs[option]} exists (use --overwrite)" in err
    assert outs[option].read_text() == MINE
    assert not any(p.exists() for o, p in outs.items() if o != option)  # nothing written
    assert main([*argv, "--overwrite"]) == 0
    assert json.loads(outs["--jsonl"].read_text().splitlines()[0])["device"] == "flock"
    assert json.loads(outs["--summary-json"].read_text())["frames"] > 300


def test_decode_tells_a_missing_folder_and_refuses_its_input_as_output(tmp_path, capsys):
    assert main(["decode", "--device", "flock", FLOCK, "--jsonl",
                 str(tmp_path / "no" / "f.jsonl")]) == 2
    assert "--jsonl: no folder" in one_error_line(capsys)
    raw = tmp_path / "bytes.raw"
    raw.write_bytes(b"\x00" * 64)
    assert main(["decode", "--device", "flock", str(raw), "--jsonl", str(raw),
                 "--overwrite"]) == 2
    assert "is the file to decode" in one_error_line(capsys)
    assert raw.read_bytes() == b"\x00" * 64


def test_decode_failing_midway_leaves_the_old_file(tmp_path, capsys, monkeypatch):
    out = tmp_path / "f.jsonl"
    out.write_text(MINE)
    real = decode_cli._decode

    def breaks_midway(decoder, source):
        for n, frame in enumerate(real(decoder, source)):
            if n == 50:
                raise decode_cli._BadInput("the capture breaks here")
            yield frame

    monkeypatch.setattr(decode_cli, "_decode", breaks_midway)
    assert main(["decode", "--device", "flock", FLOCK, "--jsonl", str(out),
                 "--overwrite"]) == 2
    assert "the capture breaks here" in one_error_line(capsys)
    assert out.read_text() == MINE and leftovers(tmp_path) == []


# -- calibrate -----------------------------------------------------------------------------


def _calibrate(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mocapd", "calibrate", "--device", "flock",
                           *args], capture_output=True, text=True, timeout=120)


def test_calibrate_keeps_a_file_that_is_not_a_calibration(tmp_path):
    out = tmp_path / "alice.toml"
    out.write_text(MINE)
    # no --port: the output is checked before the device (and the countdown)
    done = _calibrate("--out", str(out), "--countdown", "30")
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.strip() == (
        f"mocapd calibrate: error: --out: {out} exists and is not a mocapd calibration "
        "(use --overwrite) (see mocapd calibrate --help)")
    assert out.read_text() == MINE
    done = _calibrate("--out", str(tmp_path / "no" / "c.json"), "--countdown", "30")
    assert done.returncode == 2 and "--out: no folder" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


def test_calibrate_updates_a_calibration_and_overwrite_replaces_another_file(tmp_path):
    from mocapd.mocap.calibration import Calibration

    old = tmp_path / "cal.json"
    old.write_text(json.dumps({"format": "mocapd-calibration", "version": 0}))
    other = tmp_path / "notes.txt"
    other.write_text(MINE)
    for out, extra in ((old, ()), (other, ("--overwrite",))):
        done = _calibrate("--simulate", "--out", str(out), "--countdown", "0", *extra)
        assert done.returncode == 0, done.stderr
        assert Calibration.load(out).segments[0] == "pelvis"
    assert leftovers(tmp_path) == []


# -- convert, record-bvh, record, demo -----------------------------------------------------


def test_convert_keeps_an_existing_summary(tmp_path, capsys):
    summary = tmp_path / "s.json"
    summary.write_text(MINE)
    out = tmp_path / "take.bvh"
    assert main(["convert", str(tmp_path / "none.mcp"), "--bvh", str(out),
                 "--summary-json", str(summary)]) == 2
    assert f"{summary} exists (use --overwrite)" in one_error_line(capsys)
    assert summary.read_text() == MINE and not out.exists()


def test_record_bvh_keeps_an_existing_summary(tmp_path, capsys):
    summary = tmp_path / "s.json"
    summary.write_text(MINE)
    # nothing listens there: a check after subscribing would wait --wait seconds first
    assert main(["record-bvh", str(tmp_path / "t.bvh"), "--agent", "alice", "--endpoint",
                 "tcp://127.0.0.1:9", "--wait", "600", "--summary-json", str(summary)]) == 2
    assert f"{summary} exists (use --overwrite)" in one_error_line(capsys)
    assert summary.read_text() == MINE and not (tmp_path / "t.bvh").exists()


def test_record_checks_its_output_before_the_port(tmp_path, capsys):
    out = tmp_path / "take.mcr"
    out.write_text(MINE)
    assert main(["record", "--device", "flock", "--port", "/dev/ttyNOSUCH", "--out",
                 str(out)]) == 2
    assert f"{out} exists (use --overwrite)" in one_error_line(capsys)
    assert main(["record", "--device", "flock", "--port", "/dev/ttyNOSUCH", "--out",
                 str(tmp_path / "no" / "take.mcr")]) == 2
    assert "no folder" in one_error_line(capsys)
    assert out.read_text() == MINE


def test_demo_keeps_an_existing_capture_and_tells_a_missing_folder(tmp_path, capsys):
    capture = tmp_path / "take.mcr.gz"
    capture.write_text(MINE)
    ports = ["--publish", "tcp://127.0.0.1:0", "--control", "tcp://127.0.0.1:0"]
    assert main(["demo", "--save-capture", str(capture), *ports]) == 2
    assert f"--save-capture: {capture} exists (use --overwrite)" in one_error_line(capsys)
    assert capture.read_text() == MINE
    assert main(["demo", "--save-capture", str(tmp_path / "no" / "t.mcr"), *ports]) == 2
    assert "--save-capture: no folder" in one_error_line(capsys)


def test_demo_overwrite_replaces_the_capture_when_the_demo_ends(tmp_path, capsys):
    from mocapd.drivers.capture import open_capture

    capture = tmp_path / "take.mcr.gz"
    capture.write_text(MINE)
    ports = ["--publish", "tcp://127.0.0.1:0", "--control", "tcp://127.0.0.1:0"]
    assert main(["demo", "--save-capture", str(capture), "--overwrite", "--seconds", "1",
                 "--no-keyframe", *ports]) == 0
    out = capsys.readouterr().out
    partial = tmp_path / "take.partial.mcr.gz"
    assert f"recording to {partial}; it replaces {capture}" in out
    assert f"capture saved to {capture}" in out
    header = open_capture(capture).header
    assert (header.device_model, header.transport) == ("flock", "serial")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["take.mcr.gz"]


def test_a_killed_demo_leaves_the_old_capture_and_the_partial_one(tmp_path):
    from support import wait_until

    from mocapd.drivers.capture import open_capture

    capture = tmp_path / "take.mcr"
    capture.write_text(MINE)
    partial = tmp_path / "take.partial.mcr"
    proc = subprocess.Popen(
        [sys.executable, "-m", "mocapd", "demo", "--save-capture", str(capture),
         "--overwrite", "--no-keyframe", "--publish", "tcp://127.0.0.1:0", "--control",
         "tcp://127.0.0.1:0"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_until(lambda: proc.poll() is not None
                   or (partial.exists() and partial.stat().st_size >= 20000), 60.0)
        assert proc.poll() is None, proc.stdout.read()
        proc.kill()
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert capture.read_text() == MINE
    assert open_capture(partial).header.device_model == "flock"
    assert len(open_capture(partial).records()) > 10


# -- view ----------------------------------------------------------------------------------

VIEW = """
import sys
from mocapd.cli.main import main
try:
    code = main(sys.argv[1:])
except SystemExit as exc:
    code = exc.code
print("aiohttp loaded" if "aiohttp" in sys.modules else "aiohttp not loaded")
sys.exit(code)
"""


@pytest.mark.parametrize("argv", [["--http", "nope"], ["--http", "127.0.0.1:99999"],
                                  ["--endpoint", "127.0.0.1:7701"],
                                  ["--curve", "/nonexistent/keys"]])
def test_view_refuses_bad_arguments_before_loading_the_server(argv):
    done = subprocess.run([sys.executable, "-c", VIEW, "view", *argv], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    assert done.stdout.strip() == "aiohttp not loaded"
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert done.stderr.startswith("mocapd view: error: ")


# -- animate -------------------------------------------------------------------------------


def test_animate_failing_midway_leaves_the_old_files(tmp_path, capsys, monkeypatch):
    from mocapd.io import jsonl

    jsonl_out, bvh = tmp_path / "out.jsonl", tmp_path / "out.bvh"
    for path in (jsonl_out, bvh):
        path.write_text(MINE)
    real = jsonl.PostureJsonlWriter.write_frame
    written = []

    def disk_full_at_50(self, frame, t, agent):
        if len(written) == 50:
            raise OSError(28, "No space left on device", str(self.path))
        written.append(frame)
        real(self, frame, t, agent)

    monkeypatch.setattr(jsonl.PostureJsonlWriter, "write_frame", disk_full_at_50)
    argv = ["animate", "demo", "--rate", "10", "--jsonl", str(jsonl_out), "--bvh", str(bvh),
            "--overwrite"]
    assert main(argv) == 1
    err = one_error_line(capsys, code=1)
    assert err == f"mocapd animate: error: cannot write {jsonl_out}: No space left on device"
    assert jsonl_out.read_text() == MINE and bvh.read_text() == MINE
    assert leftovers(tmp_path) == []
    monkeypatch.undo()
    assert main(argv) == 0
    assert bvh.read_text().startswith("HIERARCHY") and len(jsonl_out.read_text()) > 1000
    assert leftovers(tmp_path) == []
