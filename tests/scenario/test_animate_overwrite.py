"""``mocapd animate`` keeps an existing output file unless told to replace it, like
``mocapd record``: exit 2, one line naming the file and the option, nothing rendered."""

from __future__ import annotations

import pytest

from mocapd.cli.main import main


@pytest.mark.parametrize("option", ["--bvh", "--jsonl", "--png"])
def test_an_existing_file_is_refused_without_overwrite(tmp_path, capsys, option):
    out = tmp_path / ("out" + {"--bvh": ".bvh", "--jsonl": ".jsonl", "--png": ".png"}[option])
    out.write_text("keep me\n")
    assert main(["animate", "demo", "--rate", "10", option, str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert f"{option}: {out} exists (use --overwrite)" in err[0]
    assert out.read_text() == "keep me\n"


def test_overwrite_replaces_the_file(tmp_path, capsys):
    out = tmp_path / "out.bvh"
    out.write_text("old\n")
    assert main(["animate", "demo", "--rate", "10", "--bvh", str(out), "--overwrite"]) == 0
    assert out.read_text().startswith("HIERARCHY")
    assert f"wrote {out} (101 frames)" in capsys.readouterr().err


def test_a_new_file_needs_no_option(tmp_path):
    out = tmp_path / "new.bvh"
    assert main(["animate", "demo", "--rate", "10", "--bvh", str(out), "--quiet"]) == 0
    assert out.read_text().startswith("HIERARCHY")
