"""``mocapd decode`` on the bundled captures: every family, no spurious faults."""

import json
from importlib import resources

import pytest

from mocapd.cli.main import main

CAPTURES = resources.files("mocapd.data") / "captures"
CASES = [("flock", "flock.mcr.gz", 12), ("fastrak", "fastrak-1.mcr.gz", 4),
         ("liberty", "liberty.mcr.gz", 12), ("xsens-can", "xsens.log.gz", 12),
         ("hydra", "hydra.mcr.gz", 2)]


@pytest.mark.parametrize(("model", "name", "sensors"), CASES)
def test_decode_bundled_capture(tmp_path, model, name, sensors):
    out, summary = tmp_path / "frames.jsonl", tmp_path / "summary.json"
    rc = main(["decode", "--device", model, str(CAPTURES / name), "--jsonl", str(out),
               "--summary-json", str(summary)])
    assert rc == 0
    lines = out.read_text().splitlines()
    assert len(lines) > 300
    first = json.loads(lines[0])
    assert len(first["valid"]) == sensors
    # The handshake's replies are not part of the stream: a clean capture shows no fault.
    assert json.loads(summary.read_text())["faults"] == {}
