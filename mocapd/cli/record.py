"""``mocapd record``: run a live (or simulated) device and record its traffic to a capture."""

from __future__ import annotations

import argparse
import ast
import logging
import sys
import threading
import time
from pathlib import Path
from typing import Any

from mocapd.cli._common import (
    MocapdParser,
    endpoint,
    fail,
    new_output_problem,
    open_failure,
    positive_float,
    positive_int,
    positive_seconds,
    serial_port_problem,
)
from mocapd.cli.decode import add_device_selection, add_model_options, resolve_driver
from mocapd.drivers.device import Device, DeviceState

COMMAND = "record"
HELP = ("record a device's traffic (both directions) to a capture file, or with --bvh an "
        "agent's published postures to BVH")
DESCRIPTION = """\
Open a device with its driver (the full handshake, the watchdog and reconnects of the
daemon), stream, and record every byte, HID report or CAN frame in both directions to
--out with host time stamps: a .mcr or .mcr.gz capture for serial and HID devices, a
candump .log or Vector .asc (optionally .gz) with a .json sidecar for CAN devices.
A progress line shows frames, rate, faults and state. Stops after --seconds, or on
Ctrl-C or SIGTERM, always with the device put to rest (driver shutdown) and the file
closed.

An existing --out is refused unless --overwrite (for CAN, its .json sidecar too); with
it the recording goes live to a partial capture beside it (take.mcr -> take.partial.mcr),
moved over --out when the recording ends with frames recorded: a device that never
streams, a crash or a kill leaves the old capture as it was (after a crash or kill the
partial capture holds what was recorded and reads like any capture).

With --bvh OUT.bvh --agent A it records instead the postures a running daemon publishes
for agent A (the same as `mocapd record-bvh`; see there for the options' details).

exit codes: 0 frames were recorded, 1 the device never streamed, 2 bad usage."""

log = logging.getLogger(__name__)

_S = argparse.SUPPRESS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    add_device_selection(parser, required=False)
    add_link_options(parser)
    parser.add_argument("--out", type=Path, metavar="FILE",
                        help="capture file to write (.mcr, .mcr.gz; CAN: .log, .asc)")
    postures = parser.add_argument_group("posture recording (instead of a device)")
    postures.add_argument("--bvh", type=Path, metavar="OUT.bvh",
                          help="record the published postures of --agent to this BVH file")
    postures.add_argument("--agent", help="the agent whose postures --bvh records")
    postures.add_argument("--endpoint", type=endpoint, default="tcp://127.0.0.1:7701", metavar="EP",
                          help="the daemon's data endpoint (default tcp://127.0.0.1:7701)")
    postures.add_argument("--control", type=endpoint, default=None, metavar="EP",
                          help="the daemon's control endpoint, to fetch a missing skeleton")
    postures.add_argument("--rate", type=positive_float, default=None,
                          help="frame rate of the BVH (default: the observed posture rate)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing --out when the recording ends")
    parser.add_argument("--seconds", type=positive_seconds, default=None,
                        help="stop after this many seconds of recording (default: Ctrl-C)")
    parser.add_argument("--watchdog", type=positive_float, default=2.0,
                        help="seconds without a frame before the device is reset (default 2)")
    parser.add_argument("--start-timeout", type=positive_seconds, default=None,
                        help="give up if the device is not streaming after this many seconds")
    add_model_options(parser)


def add_link_options(parser: argparse.ArgumentParser) -> None:
    """The link options (serial port, CAN interface, HID device), shared with
    ``mocapd calibrate``; :func:`link_settings` reads them back."""
    link = parser.add_argument_group("link (one of, as the device's transport needs)")
    link.add_argument("--port", default=_S, metavar="URL",
                      help="serial port or pyserial URL (/dev/ttyUSB0, a pty, socket://...)")
    link.add_argument("--baudrate", type=positive_int, default=_S,
                      help="serial line rate (default: the device setting, else 115200)")
    link.add_argument("--can-interface", default=_S, metavar="NAME",
                      help="python-can interface (socketcan, slcan, pcan, kvaser, virtual...)")
    link.add_argument("--channel", default=_S, help="CAN channel (slcan: the tty path)")
    link.add_argument("--bitrate", type=positive_int, default=_S, help="CAN bit rate")
    link.add_argument("--can-option", action="append", default=[], metavar="KEY=VALUE",
                      help="extra can.Bus argument, repeatable (sleep_after_open=0)")
    link.add_argument("--hid-path", default=_S, metavar="PATH",
                      help="HID device path as hid.enumerate() reports it")
    link.add_argument("--hid-id", default=_S, metavar="VID:PID",
                      help="HID vendor and product id in hex (1532:0300)")


def link_settings(kind: str, args: argparse.Namespace,
                  settings: dict[str, Any]) -> dict[str, Any]:
    """The ``open_link`` settings from the link options; ValueError names what is missing."""
    given = vars(args)
    if kind == "serial":
        if "port" not in given:
            raise ValueError("a serial device needs --port")
        return {"port": args.port,
                "baudrate": int(given.get("baudrate", settings.get("baudrate", 115200)))}
    if kind == "can":
        if "can_interface" not in given:
            raise ValueError("a CAN device needs --can-interface (and usually --channel)")
        out: dict[str, Any] = {"interface": args.can_interface,
                               "channel": given.get("channel", settings.get("channel"))}
        bitrate = given.get("bitrate", settings.get("bitrate"))
        if bitrate is not None:
            out["bitrate"] = int(bitrate)
        for option in args.can_option:
            key, sep, value = option.partition("=")
            if not sep or not key:
                raise ValueError(f"--can-option {option!r} is not KEY=VALUE")
            out[key.strip()] = _literal(value.strip())
        return out
    if kind == "hid":
        if "hid_path" in given:
            return {"path": args.hid_path}
        if "hid_id" in given:
            vid, sep, pid = args.hid_id.partition(":")
            try:
                return {"vendor_id": int(vid, 16), "product_id": int(pid, 16)}
            except ValueError:
                raise ValueError(f"--hid-id {args.hid_id!r} is not VID:PID in hex") from None
        # The model's own settings may name the device (the Hydra's --path, --vid/--pid).
        if settings.get("path"):
            return {"path": settings["path"]}
        vid = settings.get("vendor_id", settings.get("vid"))
        pid = settings.get("product_id", settings.get("pid"))
        if vid is not None and pid is not None:
            return {"vendor_id": int(vid), "product_id": int(pid)}
        raise ValueError("a HID device needs --hid-path or --hid-id")
    raise ValueError(f"unknown transport {kind!r}")


def _literal(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def resolve_device(args: argparse.Namespace) -> tuple[Any, dict[str, Any], dict[str, Any]] | int:
    """(driver class, settings, link settings) from ``--device``, the model and the link
    options, or an exit code after printing the error."""
    resolved = resolve_driver(args)
    if isinstance(resolved, int):
        return resolved
    cls, settings = resolved
    try:
        link = link_settings(cls.transport_kind, args, settings)
    except ValueError as exc:
        return fail(str(exc), 2)
    return cls, settings, link


def _run_bvh(args: argparse.Namespace) -> int:
    """``--bvh``: the posture recorder of ``mocapd record-bvh`` with these options."""
    from mocapd.cli import record_bvh

    if args.device is not None or args.out is not None:
        return fail("--bvh records postures; it does not take --device or --out", 2)
    if not args.agent:
        return fail("--bvh needs --agent", 2)
    argv = [str(args.bvh), "--agent", args.agent, "--endpoint", args.endpoint]
    if args.control:
        argv += ["--control", args.control]
    if args.seconds is not None:
        argv += ["--seconds", str(args.seconds)]
    if args.rate is not None:
        argv += ["--rate", str(args.rate)]
    if args.overwrite:
        argv.append("--overwrite")
    parser = MocapdParser(prog="mocapd record --bvh")
    record_bvh.add_arguments(parser)
    return record_bvh.run(parser.parse_args(argv))


def run(args: argparse.Namespace) -> int:
    if args.bvh is not None:
        return _run_bvh(args)
    if args.device is None or args.out is None:
        return fail("give --device and --out (a device capture), or --bvh and --agent "
                    "(published postures)", 2)
    problem = new_output_problem(args.out, args.overwrite)
    if problem:  # before the port is opened
        return fail(problem, 2)
    resolved = resolve_device(args)
    if isinstance(resolved, int):
        return resolved
    cls, settings, link = resolved
    if cls.transport_kind == "can":  # a CAN capture is the log and its .json sidecar
        from mocapd.drivers.capture.can_log import sidecar_path

        problem = new_output_problem(sidecar_path(args.out), args.overwrite)
        if problem:
            return fail(problem, 2)
    problem = port_problem(cls.transport_kind, link)
    if problem:
        return fail(problem, 1)
    name = args.name or args.device
    try:
        driver = cls(name, settings)
    except (ValueError, TypeError, KeyError) as exc:
        return fail(f"bad settings for {args.device}: {exc}", 2)

    from mocapd.drivers.capture import CaptureHeader, recording_wrapper

    header = CaptureHeader.new(args.device, cls.transport_kind, settings,
                               sensor_count=driver.sensor_count,
                               link={k: v for k, v in link.items() if _plain(v)})
    try:
        recorder = recording_wrapper(args.out, header, overwrite=args.overwrite)
    except FileExistsError as exc:
        return fail(f"{exc} (use --overwrite)", 2)
    except (ValueError, OSError) as exc:
        return fail(f"cannot write {args.out}: {exc}", 2)
    if recorder.replaces is not None:
        print(f"mocapd record: recording to {recorder.path}; it replaces {args.out} when the "
              f"recording ends with frames in it (until then {args.out} stays as it was: a "
              f"crash or kill leaves both, {recorder.path} holding what was recorded)",
              file=sys.stderr)

    frames = _Counter()
    device = Device(driver, link, frames, watchdog_s=args.watchdog, link_wrapper=recorder)
    progress = _ProgressLine(f"recording {name}")
    from mocapd.cli.watch import sigterm_as_ctrl_c

    device.start()
    try:
        with sigterm_as_ctrl_c():  # a service manager's stop ends the capture cleanly
            outcome = _wait(device, frames, args, progress)
    finally:
        device.stop(timeout=5.0)
        recorder.close()
    stats = device.stats()
    progress.done()
    try:
        recorder.finish(keep=stats.frames > 0)
    except OSError as exc:
        return fail(f"cannot move {recorder.path} over {args.out}: {exc.strerror or exc} "
                    f"(the recording is in {recorder.path})", 1)
    kept = f" ({args.out} kept as it was)" if recorder.replaces is not None else ""
    if outcome == "open_failed":
        return fail(f"{open_failure(device) or stats.last_error}{kept}", 1)
    interrupted = outcome == "interrupted"
    fault_text = ", ".join(f"{k}={v}" for k, v in sorted(stats.faults.items())) or "none"
    where = f"to {args.out}" if stats.frames or not kept else f"recorded{kept}"
    print(f"mocapd record: {stats.frames} frames {where} ({stats.resets} resets; "
          f"faults: {fault_text}){' - interrupted' if interrupted else ''}",
          file=sys.stderr)
    if stats.faults.get("link_settings"):
        return fail(stats.last_error, 2)
    if not stats.frames:
        return fail(f"{name} never streamed: {stats.last_error or stats.reason}{kept}", 1)
    return 0


def _wait(device: Device, frames: _Counter, args: argparse.Namespace,
          progress: _ProgressLine) -> str:
    """Block until --seconds of streaming, the start timeout or the device stopping by
    itself (returns "done"), a first open that failed ("open_failed": a one-shot command
    does not wait for a missing or busy port), or Ctrl-C ("interrupted")."""
    started: float | None = None
    t0 = time.monotonic()
    try:
        while True:
            if device.state == DeviceState.STOPPED:
                return "done"
            now = time.monotonic()
            if started is None and frames.value:
                started = now
                progress.note("streaming")
            if started is None and open_failure(device):
                return "open_failed"
            if args.seconds is not None and started is not None \
                    and now - started >= args.seconds:
                return "done"
            if started is None and args.start_timeout is not None \
                    and now - t0 > args.start_timeout:
                return "done"
            stats = device.stats()
            progress.show(f"{stats.frames} frames, {stats.rate_hz:.0f} Hz, "
                          f"{sum(stats.faults.values())} faults, {stats.state}")
            frames.wait(0.25)
    except KeyboardInterrupt:
        return "interrupted"


def resolve_reachable_device(args: argparse.Namespace
                             ) -> tuple[Any, dict[str, Any], dict[str, Any]] | int:
    """:func:`resolve_device`, then its port checked (:func:`port_problem`): the
    driver class, settings and link, or the exit status after the message."""
    resolved = resolve_device(args)
    if isinstance(resolved, int):
        return resolved
    problem = port_problem(resolved[0].transport_kind, resolved[2])
    if problem:
        return fail(problem, 1)
    return resolved


def port_problem(kind: str, link: dict[str, Any]) -> str | None:
    """The error for a missing or busy serial port (or slcan adapter tty), before the
    device is started: a one-shot command does not wait for one to appear."""
    if kind == "serial":
        return serial_port_problem(str(link["port"]), int(link.get("baudrate", 115200)))
    if kind == "can" and link.get("interface") == "slcan" and link.get("channel"):
        return serial_port_problem(str(link["channel"]).split("@")[0])
    return None


class _Counter:
    """Counts frames for the wait loop; wakes it on the first one."""

    def __init__(self) -> None:
        self.value = 0
        self._first = threading.Event()

    def __call__(self, frame: Any) -> None:
        self.value += 1
        self._first.set()

    def wait(self, timeout: float) -> None:
        if self._first.is_set():
            time.sleep(timeout)
        else:
            self._first.wait(timeout)


class _ProgressLine:
    """One status line on stderr: redrawn in place on a terminal, else a line every
    ``interval_s`` (for logs)."""

    def __init__(self, label: str, interval_s: float = 5.0) -> None:
        self.label = label
        self.interval_s = interval_s
        self._tty = sys.stderr.isatty()
        self._shown = False
        self._last = time.monotonic()

    def show(self, text: str) -> None:
        if self._tty:
            print(f"\r\033[K{self.label}: {text}", end="", file=sys.stderr, flush=True)
            self._shown = True
        elif time.monotonic() - self._last >= self.interval_s:
            self._last = time.monotonic()
            print(f"{self.label}: {text}", file=sys.stderr, flush=True)

    def note(self, text: str) -> None:
        """A line kept in a log (stderr not a terminal): the moment something began."""
        if not self._tty:
            print(f"{self.label}: {text}", file=sys.stderr, flush=True)

    def done(self) -> None:
        if self._shown:
            print("\r\033[K", end="", file=sys.stderr, flush=True)


def _plain(value: Any) -> bool:
    return isinstance(value, str | int | float | bool) or value is None
