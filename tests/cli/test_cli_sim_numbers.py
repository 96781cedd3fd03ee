"""``mocapd sim``'s own numbers are checked before anything is served: NaN and inf in any
float option (the option named), rates and line rates that are not > 0, negative waits
(the simulator's setting named): exit 2 and one line, nothing started."""

from __future__ import annotations

import pytest

from mocapd.cli.main import main

CASES = [
    (["flock", "--rate", "nan"], "--rate: 'nan' is not a finite number"),
    (["flock", "--rate", "inf"], "--rate: 'inf' is not a finite number"),
    (["flock", "--rate", "-5"], "rate_hz must be a finite number > 0, not -5.0"),
    (["flock", "--baudrate", "-1"], "baudrate must be a finite number > 0, not -1"),
    (["hydra", "--rate", "0"], "rate_hz must be a finite number > 0, not 0.0"),
    (["hydra", "--mode-switch", "nan"], "--mode-switch: 'nan' is not a finite number"),
    (["fastrak", "--cycle-hz", "nan"], "--cycle-hz: 'nan' is not a finite number"),
    (["fastrak", "--baud", "0"], "baudrate must be a finite number > 0, not 0"),
    (["liberty", "--reset-delay", "-3"], "reset_delay_s must be a finite number >= 0"),
    (["xsens-can", "--bus-bitrate", "-1"], "bitrate must be a finite number > 0, not -1"),
    (["xsens-can", "--sensors", "0"], "sensors must be an integer >= 1, not 0"),
    (["xsens-can", "--rate", "nan"], "--rate: 'nan' is not a finite number"),
]


def _exit_code(argv: list[str]) -> int:
    """``main``'s exit code: a usage error raises SystemExit, a setup error returns."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code)


@pytest.mark.parametrize(("argv", "message"), CASES, ids=[" ".join(c[0]) for c in CASES])
def test_a_bad_simulator_number_is_refused_in_one_line(argv, message, capsys):
    assert _exit_code(["sim", *argv, "--duration", "0.1"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
