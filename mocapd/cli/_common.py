"""What every CLI subcommand shares: the parser class (one-line usage errors with a hint,
"did you mean"), checked number types, errors to stderr, progress lines and the serial
ports present."""

from __future__ import annotations

import argparse
import contextlib
import difflib
import math
import os
import re
import secrets
import stat
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NoReturn

#: The program name of the command being run (``mocapd decode``), for ``fail``.
_prog = "mocapd"
#: The command line being parsed (without the program name), for ``typed_value``.
_argv: list[str] = []


def set_prog(prog: str) -> None:
    """Name the running command in the errors ``fail`` prints."""
    global _prog
    _prog = prog


def set_command_line(argv: Sequence[str]) -> None:
    """Remember the command line ``build_parser`` builds the parser for."""
    global _argv
    _argv = list(argv)


def typed_value(flag: str) -> str | None:
    """The value typed after ``flag`` (``--device flock`` or ``--device=flock``) on the
    command line being parsed, else None: lets a command add only the options of the
    model chosen (``mocapd decode --device flock --help``)."""
    for i, token in enumerate(_argv):
        if token == "--":
            break
        if token == flag and i + 1 < len(_argv):
            return _argv[i + 1]
        if token.startswith(flag + "="):
            return token[len(flag) + 1:]
    return None


def help_asked() -> bool:
    """Whether the command line being parsed asks for help."""
    tokens = _argv[:_argv.index("--")] if "--" in _argv else _argv
    return any(t in ("-h", "--help") for t in tokens)


_ROLE = re.compile(r":[a-z]+:`~?([^`]+)`")
_LITERAL = re.compile(r"``([^`]+)``")


def plain_text(text: str) -> str:
    """``text`` without reStructuredText markup (docstrings reused as help or errors):
    ``x`` -> x, :class:`~a.b.C` -> C, :func:`f` -> f."""
    def role(match: re.Match[str]) -> str:
        target = match.group(1)
        return target.rsplit(".", 1)[-1] if match.group(0).find("~") >= 0 else target

    return _LITERAL.sub(r"\1", _ROLE.sub(role, text))


#: argparse's own text for a bad choice (a model's options parser, a plugin's)
_INVALID_CHOICE = re.compile(r"invalid choice: '([^']*)' \(choose from ([^)]*)\)")


def with_suggestion(message: str) -> str:
    """``message`` with "did you mean" added after argparse's "invalid choice" text."""
    match = _INVALID_CHOICE.search(message)
    if not match:
        return message
    choices = [c.strip().strip("'") for c in match.group(2).split(",")]
    hint = did_you_mean(match.group(1), choices)
    return message[:match.end()] + hint + message[match.end():] if hint else message


def fail(message: str, code: int = 1) -> int:
    """Print ``mocapd COMMAND: error: message`` to stderr and return ``code``; a usage
    error (code 2) ends with the hint to the command's help."""
    hint = f" (see {_prog} --help)" if code == 2 else ""
    print(f"{_prog}: error: {with_suggestion(plain_text(message))}{hint}", file=sys.stderr)
    return code


def recording_path(recording: Path) -> Path:
    """Where the posture recording ``recording`` is: the path itself when it exists, else,
    for a bare name (``mocapd ctl record start --agent A NAME``'s NAME), that file in the
    daemon's default recordings directory when it is there; else the path unchanged (for
    the caller's error)."""
    from mocapd.daemon.recording_store import default_recordings_dir

    if recording.exists() or len(recording.parts) != 1:
        return recording
    stored = default_recordings_dir() / recording
    return stored if stored.is_file() else recording


def recording_missing(recording: Path) -> str | None:
    """The error for a recording that is not there: the places looked in, or None."""
    from mocapd.daemon.recording_store import default_recordings_dir

    if recording.exists():
        return None
    where = (f" nor in the daemon's default recordings directory {default_recordings_dir()}"
             " (a config's [daemon] recordings_dir: give the path)"
             if len(recording.parts) == 1 else "")
    return f"{recording}: no such file here{where}"


def new_output_problem(path: Path, overwrite: bool) -> str | None:
    """Why ``path`` cannot be written as a command's output, or None: it is a file and
    ``--overwrite`` was not given (a device or a pipe is written to), it is a folder, or
    its folder does not exist or may not be written in. Checked before a command's work
    starts, so a user is not told after waiting for it."""
    if path.is_dir():
        return f"{path} is a folder"
    if path.exists() and not path.is_file():
        return None  # a device or a pipe (/dev/null, /dev/stdout): nothing is replaced
    if path.exists() and not overwrite:
        return f"{path} exists (use --overwrite)"
    return folder_problem(path)


def folder_problem(path: Path) -> str | None:
    """Why no file ``path`` can be made in its folder (none, or not writable), or None."""
    folder = path.parent
    if not folder.is_dir():
        return (f"{folder} is not a folder" if folder.exists()
                else f"no folder {str(folder)!r} to write {path.name} in")
    if not os.access(folder, os.W_OK | os.X_OK):
        return f"cannot write in {folder} (permission denied)"
    return None


def _part_suffix(path: Path) -> str:
    """The suffix a writer chooses the format by (``.png``, ``.mcr.gz``)."""
    suffixes = path.suffixes
    if len(suffixes) >= 2 and suffixes[-1].lower() == ".gz":
        return "".join(suffixes[-2:])
    return path.suffix


class WholeFiles:
    """A command's outputs written whole: :meth:`part` gives the new file beside an
    output to write instead of it, :meth:`commit` moves every part over its output
    (``os.replace``), :meth:`discard` (or leaving the ``with`` block without a commit)
    removes the parts left. So an output is always the old file or the whole new one,
    never a part (an error, a crash, a full disk, Ctrl-C).

    A part has its output's suffix (writers choose formats by it) and the permissions a
    file made there would have (an existing file's, else the umask's). An output through
    a symlink writes the file linked to; one that is not a regular file (``/dev/null``,
    a FIFO) is written to directly."""

    def __init__(self) -> None:
        self._parts: list[tuple[Path, Path]] = []

    def part(self, path: Path) -> Path:
        """The file to write for ``path``."""
        target = Path(os.path.realpath(path))
        if target.exists() and not target.is_file():
            return path
        while True:
            part = target.with_name(f".{target.name}.{secrets.token_hex(4)}.part"
                                    f"{_part_suffix(target)}")
            try:
                fd = os.open(part, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
                break
            except FileExistsError:
                continue
        self._parts.append((part, target))
        try:
            if target.is_file():
                os.chmod(fd, stat.S_IMODE(target.stat().st_mode))
        finally:
            os.close(fd)
        return part

    def commit(self) -> None:
        """Move every part over its output."""
        while self._parts:
            part, target = self._parts[0]
            os.replace(part, target)
            self._parts.pop(0)

    def discard(self) -> None:
        """Remove the parts not committed."""
        for part, _ in self._parts:
            with contextlib.suppress(OSError):
                part.unlink()
        self._parts.clear()

    def __enter__(self) -> WholeFiles:
        return self

    def __exit__(self, *exc: object) -> None:
        self.discard()


@contextlib.contextmanager
def replaced_whole(path: Path) -> Iterator[Path]:
    """The file to write for ``path`` (:class:`WholeFiles`): when the block ends
    normally it replaces ``path``, when it raises it is removed."""
    with WholeFiles() as files:
        part = files.part(path)
        yield part
        files.commit()


def write_text_whole(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` whole or not at all (:func:`replaced_whole`)."""
    with replaced_whole(path) as part:
        part.write_text(text, encoding="utf-8")


def figure_problem(option: str, path: Path) -> str | None:
    """Why a figure cannot be drawn to ``path`` (matplotlib missing, a suffix it cannot
    write, no folder), as the error line for ``option``; None when it can."""
    from mocapd.plots.canvas import PlotUnavailable, check_path, require

    try:
        require()
    except PlotUnavailable as exc:
        return f"{option}: {exc}"
    problem = check_path(path)
    return f"{option}: {problem}" if problem else None


def target_rig(name: str | None) -> tuple[Any, str | None]:
    """``(the rig map --target names or None, None)`` or ``(None, the error line)``."""
    if name is None:
        return None, None
    from mocapd.io.bvh import BvhError
    from mocapd.io.retarget import load_rig_map

    try:
        return load_rig_map(name), None
    except BvhError as exc:
        hint = ""
        if not Path(name).exists() and len(Path(name).parts) == 1:
            from mocapd.io.retarget import shipped_rigs

            hint = did_you_mean(name, shipped_rigs())
        return None, f"--target: {exc}{hint}"


def did_you_mean(word: str, candidates: Sequence[str]) -> str:
    """``"; did you mean X?"`` for the closest candidate, or ``""``.

    Options are compared without their leading dashes, which every flag shares (with
    them ``--port`` is as close to ``--ert`` as ``--secnds`` is to ``--seconds``), a
    negative ``--no-X`` only for a word that starts with "no", and only a close match is
    offered (a typo, not a word sharing a few letters: ``--port`` is not ``--format``);
    a word that begins exactly one candidate is taken as that one cut short."""
    def bare(text: str) -> str:
        return text.lstrip("-") if text.startswith("--") else text

    negative = bare(word).startswith("no")
    by_bare: dict[str, str] = {}
    for candidate in candidates:
        if candidate.startswith("--no-") and not negative:
            continue
        by_bare.setdefault(bare(candidate), candidate)
    # A word that starts one candidate alone is that one cut short (stat: status).
    starting = [c for c in by_bare if c.startswith(bare(word))] if bare(word) else []
    close = starting if len(starting) == 1 else difflib.get_close_matches(
        bare(word), list(by_bare), n=1, cutoff=0.7)
    return f"; did you mean {by_bare[close[0]]}?" if close else ""


class MocapdParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line and a hint
    (``mocapd decode: error: ... (see mocapd decode --help)``), not the whole usage, and
    which suggests the closest command, choice or option for a mistyped one.

    ``unknown_option_hint`` (settable per parser): ``hint(flag) -> str | None``, a
    sentence about an unrecognised flag (e.g. that it belongs to another device model).
    """

    unknown_option_hint: Callable[[str], str | None] | None = None
    #: ``(label, actions)``: options the usage line folds into one ``[label]`` after its
    #: first part (a device model's options: ``--device flock [flock options]``)
    usage_folded: tuple[str, Sequence[argparse.Action]] | None = None

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {plain_text(message)} (see {self.prog} --help)\n")

    def format_help(self) -> str:
        return plain_text(self._with_folded_usage(super().format_help))

    def format_usage(self) -> str:
        return plain_text(self._with_folded_usage(super().format_usage))

    def _with_folded_usage(self, render: Callable[[], str]) -> str:
        if self.usage_folded is None or self.usage is not None:
            return render()
        label, folded = self.usage_folded
        shown = [a for a in self._actions if a not in folded]
        formatter = self._get_formatter()
        prefix = "usage: "
        formatter.add_usage(None, shown, self._mutually_exclusive_groups, prefix=prefix)
        line = formatter.format_help().strip()[len(prefix):]
        device = next((a for a in shown if "--device" in a.option_strings), None)
        where = f"--device {device.metavar}" if device is not None else None
        if where and where in line:
            line = line.replace(where, f"{where} [{label}]", 1)
        else:
            line = f"{line} [{label}]"
        self.usage = line.replace("%", "%%").replace(self.prog, "%(prog)s", 1)
        try:
            return render()
        finally:
            self.usage = None

    def _check_value(self, action: argparse.Action, value: Any) -> None:
        if action.choices is None or value in action.choices:
            return
        choices = [str(c) for c in action.choices]
        hint = did_you_mean(str(value), choices)
        if isinstance(action, argparse._SubParsersAction):
            raise argparse.ArgumentError(
                None, f"unknown command {value!r}{hint} (commands: {', '.join(choices)})")
        raise argparse.ArgumentError(
            action, f"invalid choice {value!r}{hint} (choose from {', '.join(choices)})")

    def parse_args(self, args: Sequence[str] | None = None,  # type: ignore[override]
                   namespace: argparse.Namespace | None = None) -> argparse.Namespace:
        parsed, extras = self.parse_known_args(args, namespace)
        if extras:
            parser = self._chosen(parsed)
            parser.error(parser._unrecognized(extras))
        return parsed

    def _chosen(self, parsed: argparse.Namespace) -> MocapdParser:
        """The deepest subcommand parser the parsed command line went into."""
        for action in self._actions:
            if isinstance(action, argparse._SubParsersAction):
                name = getattr(parsed, action.dest or "", None)
                sub = action.choices.get(name) if name is not None else None
                if isinstance(sub, MocapdParser):
                    return sub._chosen(parsed)
        return self

    def _unrecognized(self, extras: list[str]) -> str:
        text = f"unrecognized arguments: {' '.join(extras)}"
        flag = next((e.partition("=")[0] for e in extras if e.startswith("-")), None)
        if flag is None:
            return text
        hint = self.unknown_option_hint(flag) if self.unknown_option_hint else None
        if hint:
            return f"{text}; {hint}"
        return text + did_you_mean(flag, [f for f in self._option_string_actions
                                          if f.startswith("--")])


# -- checked numbers ---------------------------------------------------------------------


def _number_type(kind: type, test: Callable[[float], bool], wanted: str,
                 allow_inf: bool = False) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {wanted}") from None
        if isinstance(value, float) and (math.isnan(value)
                                         or (math.isinf(value) and not allow_inf)):
            raise argparse.ArgumentTypeError(f"{text!r} is not {wanted}")
        if not test(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not {wanted}")
        return value

    parse.__name__ = wanted
    return parse


#: A finite number (angles, coordinates).
finite_float = _number_type(float, lambda v: True, "a finite number")
#: A finite number > 0 (durations, rates, heights, tolerances).
positive_float = _number_type(float, lambda v: v > 0, "a finite number > 0")
#: A finite number >= 0 (noise, countdowns, optional waits).
non_negative_float = _number_type(float, lambda v: v >= 0, "a finite number >= 0")
#: A number > 0, or inf (a pace: as fast as possible).
positive_or_inf = _number_type(float, lambda v: v > 0, "a number > 0 or inf", allow_inf=True)
#: A probability in [0, 1].
probability = _number_type(float, lambda v: 0 <= v <= 1, "a probability in [0, 1]")
#: An integer > 0 (baud rates, bit rates, counts).
positive_int = _number_type(int, lambda v: v > 0, "an integer > 0")
#: An integer >= 0 (seeds, queue sizes).
non_negative_int = _number_type(int, lambda v: v >= 0, "an integer >= 0")
#: An action weight in [0, 1].
weight = _number_type(float, lambda v: 0 <= v <= 1, "a weight in [0, 1]")
#: Seconds, > 0 and finite (``--seconds``, ``--duration``, timeouts).
positive_seconds = _number_type(float, lambda v: v > 0, "a duration in seconds > 0")


_TRANSPORTS = ("tcp", "ipc", "inproc", "pgm", "epgm", "vmci", "ws", "wss")


def endpoint(text: str) -> str:
    """A ZeroMQ endpoint (``tcp://host:port``, ``ipc://path``...); a bare ``host:port``
    or port is refused with the ``tcp://`` form suggested."""
    transport, sep, address = text.partition("://")
    if sep and transport in _TRANSPORTS and address:
        return text
    if not sep:
        host, colon, port = text.rpartition(":")
        if port.isdigit():
            suggestion = f"tcp://{host or '127.0.0.1'}:{port}" if colon else \
                f"tcp://127.0.0.1:{port}"
            raise argparse.ArgumentTypeError(
                f"{text!r} is not a ZeroMQ endpoint; did you mean {suggestion}?")
    raise argparse.ArgumentTypeError(
        f"{text!r} is not a ZeroMQ endpoint (TRANSPORT://ADDRESS, e.g. tcp://127.0.0.1:7701)")


endpoint.__name__ = "endpoint"


# -- progress ----------------------------------------------------------------------------


class Progress:
    """A one-line progress indicator on stderr, redrawn in place when stderr is a tty."""

    def __init__(self, label: str, total: int | None = None) -> None:
        self.label = label
        self.total = total
        self._tty = sys.stderr.isatty()
        self._last_shown = -1

    def update(self, done: int) -> None:
        if self.total:
            pct = int(100 * done / self.total)
            if pct == self._last_shown:
                return
            self._last_shown = pct
            text = f"{self.label}: {done}/{self.total} ({pct}%)"
        else:
            text = f"{self.label}: {done}"
        if self._tty:
            print("\r" + text, end="", file=sys.stderr, flush=True)

    def done(self, summary: str = "") -> None:
        if self._tty:
            print("\r\033[K", end="", file=sys.stderr)
        if summary:
            print(f"{self.label}: {summary}", file=sys.stderr)


# -- serial ports ------------------------------------------------------------------------


def serial_ports_present() -> str:
    """The serial ports this host has (pyserial's ``list_ports``), as one phrase."""
    try:
        from serial.tools import list_ports

        ports = sorted(list_ports.comports(), key=lambda p: p.device)
    except Exception as exc:  # an odd platform must not hide the real error
        return f"serial ports could not be listed ({exc})"
    if not ports:
        return "no serial port present"
    listed = [p.device + (f" ({p.description})" if p.description and p.description != "n/a"
                          else "") for p in ports]
    return "serial ports present: " + ", ".join(listed)


def open_failure(device: Any) -> str | None:
    """Why a one-shot command's device could not be opened, when it never streamed and
    its first open failed (a missing or busy port), with the serial ports present; else
    None. The daemon keeps retrying such a device; a one-shot command stops."""
    stats = device.stats()
    if stats.frames or not stats.faults.get("open_failed"):
        return None
    return f"{stats.last_error}; {serial_ports_present()}"


def serial_port_problem(port: str, baudrate: int = 115200) -> str | None:
    """The one-line error for a serial ``port`` that is missing or busy (with the ports
    present), found by opening it as the driver will (exclusively) and closing it again;
    None for a port that opens or a pyserial URL (``socket://``...)."""
    if "://" in port:
        return None
    if not os.path.exists(port):
        return f"{port}: no such port; {serial_ports_present()}"
    from mocapd.drivers.transports.errors import LinkError, LinkOpenError
    from mocapd.drivers.transports.serial_link import SerialLink

    try:
        link = SerialLink(port, baudrate)
    except LinkOpenError as exc:
        return f"{exc}; {serial_ports_present()}"
    except LinkError:
        return None  # bad settings: the driver's own open reports them
    link.close()
    return None
