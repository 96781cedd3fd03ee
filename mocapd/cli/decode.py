"""``mocapd decode``: a capture file or a raw byte stream -> one JSON line per SensorFrame."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from mocapd.cli._common import (
    MocapdParser,
    fail,
    help_asked,
    new_output_problem,
    replaced_whole,
    serial_ports_present,
    typed_value,
    write_text_whole,
)
from mocapd.drivers import registry
from mocapd.drivers.decoder import Decoder

if TYPE_CHECKING:
    from mocapd.drivers.capture import Capture

COMMAND = "decode"
HELP = "decode a capture or raw byte file offline into JSON lines of sensor frames"
DESCRIPTION = """\
Decode a recorded device stream offline with the device's own codec and write one JSON
line per sensor frame (SensorFrame.to_dict(); NaN becomes null). FILE is a mocapd
capture (.mcr / .mcr.gz, serial or HID), a CAN capture for CAN devices (candump .log or
.asc, optionally .gz, with its .json sidecar if it has one) or, for serial devices, a
raw byte file as read from the port (--raw forces that reading). A summary of frames
and counted faults goes to stderr (and --summary-json). Device options default to the
settings in the capture header, then to the model's defaults; options typed here (those
that differ from the model's defaults) override both. An existing --jsonl or
--summary-json file is refused unless --overwrite is given; the JSON lines appear whole
when the decoding ends (an error or Ctrl-C leaves the file as it was).

exit codes: 0 frames decoded, 1 no frame decoded or the model is unavailable,
2 bad usage or an unreadable input file."""

log = logging.getLogger(__name__)


def add_device_selection(parser: argparse.ArgumentParser, required: bool = True) -> None:
    """``--device`` with every registered model and ``--name``."""
    models = registry.registered_models()
    parser.add_argument("--device", required=required, choices=models, metavar="MODEL",
                        help=f"device model: {', '.join(models) or 'none registered'}; "
                             "--device MODEL --help lists the model's options")
    parser.add_argument("--name", default=None,
                        help="device name stamped in frames (default: the model)")


def add_model_options(parser: argparse.ArgumentParser) -> registry.ModelOptions:
    """The chosen model's own options (``DriverClass.add_arguments``), as one group.

    Only the model typed after ``--device`` gets its options added (so its help lists
    them alone); without one, help lists none and says how to see them, and a command
    line gets every model's (an abbreviated ``--dev``). A flag of another model is
    refused naming the model it belongs to."""
    classes = registry.driver_classes()
    chosen = typed_value("--device")
    if chosen in classes:
        shown = {chosen: classes[chosen]}
    elif help_asked():
        shown = {}
        parser.epilog = ("Each device model has its own options: "
                         f"{parser.prog} --device MODEL --help lists them.")
    else:
        shown = dict(classes)
    before = set(parser._actions)
    options = registry.ModelOptions(parser, shown)
    parser.set_defaults(_model_options=options)
    if isinstance(parser, MocapdParser):
        parser.unknown_option_hint = _other_model_hint(chosen, classes)
        if len(shown) == 1:  # the usage line folds the model's options into one word
            added = [a for a in parser._actions if a not in before]
            parser.usage_folded = (f"{chosen} options", added)
    return options


def _other_model_hint(chosen: str | None, classes: dict[str, Any]) -> Any:
    """``hint(flag)``: which models have ``flag``, when the chosen one has not."""
    def hint(flag: str) -> str | None:
        owners = []
        for model, cls in sorted(classes.items()):
            probe = argparse.ArgumentParser(add_help=False)
            try:
                cls.add_arguments(probe)
            except Exception:  # a plugin bug is reported where its options are added
                continue
            if flag in probe._option_string_actions:
                owners.append(model)
        if not owners or chosen is None:
            return None
        return f"{flag} is an option of --device {', '.join(owners)}, not of --device {chosen}"
    return hint


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    add_device_selection(parser)
    add_model_options(parser)
    parser.add_argument("file", metavar="FILE", type=Path, help="capture, CAN log or raw bytes")
    parser.add_argument("--jsonl", required=True, metavar="OUT",
                        help="output file of JSON lines ('-' for stdout)")
    parser.add_argument("--summary-json", metavar="PATH", type=Path,
                        help="also write the summary as a JSON object")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing --jsonl or --summary-json file")
    parser.add_argument("--raw", action="store_true",
                        help="treat FILE as raw serial bytes even if it looks like a capture")


def resolve_driver(args: argparse.Namespace) -> tuple[Any, dict[str, Any]] | int:
    """(driver class, settings from the typed options) or an exit code after an error."""
    try:
        cls = registry.get_driver(args.device)
    except registry.UnknownModelError as exc:
        return fail(str(exc), 1)
    try:
        settings = args._model_options.settings(args.device, args)
    except registry.ModelOptionError as exc:
        return fail(str(exc), 2)
    return cls, settings


def run(args: argparse.Namespace) -> int:
    resolved = resolve_driver(args)
    if isinstance(resolved, int):
        return resolved
    cls, settings = resolved
    path: Path = args.file
    outputs = [("--summary-json", args.summary_json)]
    if args.jsonl != "-":
        outputs.insert(0, ("--jsonl", Path(args.jsonl)))
    for option, output in outputs:
        problem = None if output is None else new_output_problem(output, args.overwrite)
        if problem is None and output is not None and path.is_file() \
                and output.is_file() and output.samefile(path):
            problem = f"{output} is the file to decode"
        if problem:
            return fail(f"{option}: {problem}", 2)
    if path.is_char_device():
        return fail(f"{path} is a device, not a file: decode reads recordings (record the "
                    f"port first: mocapd record --device {args.device} --port {path} "
                    "--out take.mcr)", 2)
    if not path.exists() and str(path).startswith("/dev/"):
        return fail(f"{path}: no such file; {serial_ports_present()}", 2)
    try:
        source = _open_source(cls, path, force_raw=args.raw)
    except _BadInput as exc:
        return fail(str(exc), 2)
    if source.header_settings:
        settings = _with_header(args, settings, source.header_settings)
    name = args.name or args.device
    try:
        decoder = cls.decoder_for(name, settings)
    except NotImplementedError as exc:
        return fail(str(exc), 1)
    except (ValueError, TypeError, KeyError) as exc:
        return fail(f"bad settings for {args.device}: {exc}", 2)

    frames = 0
    t0 = time.perf_counter()
    try:
        with _output(args.jsonl) as out:
            for frame in _decode(decoder, source):
                frame.sequence = frames
                frames += 1
                out.write(json.dumps(_json_safe(frame.to_dict()), allow_nan=False) + "\n")
    except _BadInput as exc:
        return fail(str(exc), 2)
    elapsed = time.perf_counter() - t0
    faults = decoder.faults.snapshot()
    summary = {
        "file": str(path),
        "device": args.device,
        "input": source.kind,
        "records": source.records,
        "bytes": source.bytes,
        "frames": frames,
        "faults": faults,
        "capture_problem": source.problem(),
        "seconds": round(elapsed, 6),
    }
    fault_text = ", ".join(f"{k}={v}" for k, v in sorted(faults.items())) or "none"
    print(f"mocapd decode: {frames} frames from {path} ({source.kind}, {source.bytes} bytes); "
          f"faults: {fault_text}", file=sys.stderr)
    if not frames and source.bytes:
        print(f"mocapd decode: {_why_no_frame(cls, source)}", file=sys.stderr)
    if summary["capture_problem"]:
        print(f"mocapd decode: capture ends early: {summary['capture_problem']}",
              file=sys.stderr)
    if args.summary_json:
        try:
            write_text_whole(args.summary_json, json.dumps(summary, indent=2) + "\n")
        except OSError as exc:
            return fail(f"cannot write {args.summary_json}: {exc.strerror or exc}", 1)
    return 0 if frames else 1


#: Model options that shape the byte stream: wrong ones decode nothing.
_SHAPE_OPTIONS = ("--birds", "--ert", "--group", "--format", "--stations", "--items",
                  "--model", "--units", "--sensors", "--base-id", "--id-map", "--id-stride",
                  "--extended-ids", "--quat-scale")


def _model_flags(cls: Any) -> set[str]:
    probe = argparse.ArgumentParser(add_help=False)
    try:
        cls.add_arguments(probe)
    except Exception:  # a plugin bug is reported where its options are added
        return set()
    return set(probe._option_string_actions)


def _why_no_frame(cls: Any, source: _Source) -> str:
    """What may explain no frame from a non-empty input."""
    flags = _model_flags(cls)
    shape = [f for f in _SHAPE_OPTIONS if f in flags]
    settings = ("the capture header's settings were used; options typed override them"
                if source.header_settings else "no capture header: the model's defaults "
                "were used unless typed")
    check = f" (check {', '.join(shape)})" if shape else ""
    return (f"no frame in {source.bytes} bytes: the device options may not match how "
            f"the {cls.model} was set up when this was recorded{check}; {settings}. "
            f"Or the file is not a {cls.model} stream.")


def _with_header(args: argparse.Namespace, typed: dict[str, Any],
                 header: dict[str, Any]) -> dict[str, Any]:
    """Model defaults, then the capture header's settings, then the typed options (those
    that differ from the defaults)."""
    defaults = args._model_options.settings(args.device, argparse.Namespace())
    overrides = {k: v for k, v in typed.items() if k not in defaults or defaults[k] != v}
    return {**defaults, **header, **overrides}


class _BadInput(Exception):
    pass


class _Source:
    """What the input file holds, as the decoder is fed, and what was fed."""

    def __init__(self, kind: str, items: Iterator[tuple[Any, int]],
                 header_settings: dict[str, Any], capture: Capture) -> None:
        self.kind = kind
        self.items = items
        self.header_settings = header_settings
        self.records = 0
        self.bytes = 0
        self._capture = capture

    def problem(self) -> str | None:
        return self._capture.problem


#: what the summary calls each capture format
_INPUT_KINDS = {"mcr": "capture", "mcr.gz": "capture", "candump": "CAN log", "asc": "CAN log",
                "raw": "raw bytes"}


def _open_source(cls: Any, path: Path, *, force_raw: bool) -> _Source:
    from mocapd.drivers.capture import CaptureError, read_capture

    try:
        capture = read_capture(path, raw=force_raw)
    except CaptureError as exc:
        raise _BadInput(str(exc)) from exc
    kind = cls.transport_kind
    if capture.format == "raw" and kind != "serial":
        raise _BadInput(f"{path}: not a {kind} capture (raw bytes only decode for serial "
                        "devices; record one with mocapd record)")
    if capture.transport != kind:
        raise _BadInput(f"{path}: a {capture.transport} capture; {cls.model} is a {kind} "
                        "device")
    header = capture.header
    if header is not None and header.device_model != cls.model:
        raise _BadInput(f"{path}: capture of device {header.device_model!r}, not {cls.model!r}")
    return _Source(_INPUT_KINDS[capture.format], capture.device_chunks(),
                   header.settings if header is not None else {}, capture)


def _decode(decoder: Decoder, source: _Source) -> Iterator[Any]:
    for item, received_ns in source.items:
        source.records += 1
        source.bytes += len(item.data) if hasattr(item, "arbitration_id") else len(item)
        yield from decoder.feed(item, received_ns)


@contextlib.contextmanager
def _output(target: str) -> Iterator[IO[str]]:
    """stdout for ``-``, else a file that replaces ``target`` whole when the block ends
    without an error (:func:`replaced_whole`)."""
    if target == "-":
        try:
            yield sys.stdout
        finally:
            sys.stdout.flush()
        return
    with replaced_whole(Path(target)) as part, open(part, "w", encoding="utf-8") as out:
        yield out


def _json_safe(value: Any) -> Any:
    """NaN / inf -> None, so every line is strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    return value
