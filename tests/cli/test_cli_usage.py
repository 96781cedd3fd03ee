"""The whole CLI's usage errors: one line and a hint, "did you mean" for mistyped
commands, choices and options, checked numbers, no reStructuredText markup in help."""

from __future__ import annotations

import re

import pytest

from mocapd.cli.main import build_parser, main
from mocapd.drivers import registry


def usage_error(capsys, *argv: str) -> str:
    """The stderr of a command line argparse refuses (exit 2), checked to be one line."""
    with pytest.raises(SystemExit) as exit_:
        main(list(argv))
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert "usage:" not in err
    return err.strip()


def test_unknown_command_suggests_the_closest(capsys):
    err = usage_error(capsys, "decod")
    assert err.startswith("mocapd: error: unknown command 'decod'; did you mean decode?")
    assert err.endswith("(see mocapd --help)")


def test_bad_choice_suggests_the_closest(capsys):
    if "flock" not in registry.driver_classes():
        pytest.skip("flock driver not registered")
    err = usage_error(capsys, "decode", "--device", "flok", "x", "--jsonl", "-")
    assert err.startswith("mocapd decode: error: argument --device: invalid choice 'flok'; "
                          "did you mean flock?")
    assert err.endswith("(see mocapd decode --help)")
    err = usage_error(capsys, "ctl", "floor", "a", "tuch")
    assert "did you mean touch?" in err and err.startswith("mocapd ctl floor: error")


def test_mistyped_option_suggests_the_closest(capsys):
    err = usage_error(capsys, "watch", "--secnds", "1")
    assert "unrecognized arguments: --secnds 1; did you mean --seconds?" in err
    assert err.startswith("mocapd watch: error:")


def test_a_word_cut_short_suggests_the_one_it_begins(capsys):
    """ctl stat is status cut short (start is closer letter by letter)."""
    err = usage_error(capsys, "ctl", "stat")
    assert "unknown command 'stat'; did you mean status?" in err


def test_a_mistyped_rig_suggests_the_shipped_one(capsys, tmp_path):
    assert main(["animate", "demo", "--target", "mixamoo", "--bvh",
                 str(tmp_path / "out.bvh")]) == 2
    err = capsys.readouterr().err
    assert "no rig map 'mixamoo'" in err and "did you mean mixamo?" in err
    assert len(err.strip().splitlines()) == 1


def test_an_option_far_from_every_flag_gets_no_suggestion(capsys):
    """The shared leading dashes do not make a flag close: decode has no --port, and
    --ert (the only flag with "rt") is no suggestion for it."""
    if "flock" not in registry.driver_classes():
        pytest.skip("flock driver not registered")
    err = usage_error(capsys, "decode", "--device", "flock", "--port", "x", "f", "--jsonl", "-")
    assert "unrecognized arguments: --port" in err and "did you mean" not in err
    err = usage_error(capsys, "decode", "--device", "flock", "--brids", "3", "f", "--jsonl", "-")
    assert "did you mean --birds?" in err


def test_missing_required_option_is_one_line(capsys):
    err = usage_error(capsys, "record-bvh", "out.bvh")
    assert "required: --agent" in err and err.endswith("(see mocapd record-bvh --help)")


def test_errors_found_by_a_command_carry_its_name_and_the_hint(tmp_path, capsys):
    if "flock" not in registry.driver_classes():
        pytest.skip("flock driver not registered")
    assert main(["decode", "--device", "flock", str(tmp_path / "none.mcr"),
                 "--jsonl", "-"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mocapd decode: error:") and "none.mcr" in err
    assert err.endswith("(see mocapd decode --help)")


@pytest.mark.parametrize("argv", [
    ["record", "--device", "flock", "--port", "loop://", "--out", "x.mcr", "--seconds", "nan"],
    ["record", "--device", "flock", "--port", "loop://", "--out", "x.mcr", "--seconds", "-1"],
    ["record", "--device", "flock", "--port", "loop://", "--out", "x.mcr", "--baudrate", "-1"],
    ["record", "--device", "flock", "--port", "loop://", "--out", "x.mcr",
     "--start-timeout", "inf"],
    ["record", "--bvh", "x.bvh", "--agent", "a", "--rate", "nan"],
    ["record-bvh", "x.bvh", "--agent", "a", "--rate", "0"],
    ["record-bvh", "x.bvh", "--agent", "a", "--seconds", "inf"],
    ["watch", "--seconds", "nan"],
    ["watch", "--interval", "-1"],
    ["relay", "--xsub", "tcp://127.0.0.1:1", "--xpub", "tcp://127.0.0.1:2", "--seconds", "0"],
    ["sim", "flock", "--duration", "nan"],
    ["sim", "flock", "--speed", "0"],
    ["sim", "flock", "--drop-rate", "1.5"],
    ["sim", "flock", "--noise-mm", "-1"],
    ["calibrate", "--device", "flock", "--simulate", "--out", "c.json", "--timeout", "nan"],
    ["calibrate", "--device", "flock", "--simulate", "--out", "c.json", "--heading", "inf"],
    ["ctl", "start", "a", "b", "--weight", "nan"],
    ["ctl", "--timeout", "0", "status"],
    ["skeleton", "--height", "-1.7"],
    ["eval-mocap", "--seconds", "nan"],
    ["demo", "--seconds", "inf"],
    ["animate", "demo", "--rate", "nan"],
    ["animate", "demo", "--png-frames", "0"],
])
def test_bad_numbers_are_refused_naming_the_option(capsys, argv):
    if "--device" in argv and "flock" not in registry.driver_classes():
        pytest.skip("flock driver not registered")
    err = usage_error(capsys, *argv)
    flag = next(a for a in reversed(argv) if a.startswith("--"))
    assert f"argument {flag}: " in err, err


def test_inf_is_a_pace_but_not_a_duration(capsys):
    from mocapd.cli._common import positive_or_inf, positive_seconds

    assert positive_or_inf("inf") == float("inf")
    with pytest.raises(Exception, match="not a duration"):
        positive_seconds("inf")


def _help_texts():
    parser = build_parser()
    stack = [parser]
    while stack:
        p = stack.pop()
        yield p.prog, p.format_help()
        for action in p._actions:
            if hasattr(action, "choices") and isinstance(action.choices, dict):
                stack += [c for c in action.choices.values() if hasattr(c, "format_help")]


def test_no_restructuredtext_markup_in_help():
    markup = re.compile(r"``|:(class|func|meth|mod|attr|data):`")
    texts = dict(_help_texts())
    assert len(texts) > 20
    for prog, text in texts.items():
        assert not markup.search(text), f"{prog} --help: {markup.search(text).group(0)}"


def test_a_models_bad_choice_suggests_the_closest(tmp_path, capsys):
    if "flock" not in registry.driver_classes():
        pytest.skip("flock driver not registered")
    raw = tmp_path / "x.bin"
    raw.write_bytes(b"0")
    assert main(["decode", "--device", "flock", "--format", "pos-qat", str(raw),
                 "--jsonl", "-"]) == 2
    err = capsys.readouterr().err.strip()
    assert "argument --format: invalid choice: 'pos-qat'" in err
    assert "did you mean pos-quat?" in err and len(err.splitlines()) == 1


def test_a_mistyped_built_in_motion_suggests_it(capsys):
    """sim --motion takes warm_up or a BVH file: a near miss of warm_up says so."""
    if "flock" not in registry.simulator_classes():
        pytest.skip("flock simulator not registered")
    assert main(["sim", "flock", "--motion", "warmup"]) == 2
    err = capsys.readouterr().err
    assert "--motion warmup: no such BVH file; did you mean warm_up?" in err
    assert len(err.strip().splitlines()) == 1, err
    assert main(["sim", "flock", "--motion", "nowhere/take.bvh"]) == 2
    assert "no such BVH file (the built-in motion is warm_up)" in capsys.readouterr().err


def readme_commands() -> list[list[str]]:
    """The mocapd command lines of the README's shell blocks (comments and a trailing &
    dropped)."""
    import re
    import shlex

    from support import REPO

    text = (REPO / "README.md").read_text(encoding="utf-8")
    lines = []
    for block in re.findall(r"```sh\n(.*?)```", text, re.DOTALL):
        for line in block.splitlines():
            line = line.split(" #", 1)[0].strip().rstrip("&").strip()
            if line.startswith(".venv/bin/mocapd "):
                lines.append(shlex.split(line)[1:])
    return lines


def test_every_readme_command_line_parses():
    """A new user copies the README's commands: each parses (no usage error)."""
    from mocapd.cli.main import build_parser

    commands = readme_commands()
    assert len(commands) > 10
    for argv in commands:
        if argv == ["--help"]:
            continue
        try:
            build_parser(argv).parse_args(argv)
        except SystemExit as exc:  # pragma: no cover - the failure's message
            raise AssertionError(f"README: mocapd {' '.join(argv)}: usage error") from exc
