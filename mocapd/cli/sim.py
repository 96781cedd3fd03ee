"""``mocapd sim``: run a simulated device (or replay a capture) and serve it until Ctrl-C."""

from __future__ import annotations

import argparse
import contextlib
import inspect
import logging
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mocapd.cli._common import (
    fail,
    non_negative_float,
    non_negative_int,
    plain_text,
    positive_or_inf,
    positive_seconds,
    probability,
)
from mocapd.drivers import registry

if TYPE_CHECKING:
    from mocapd.drivers.capture import Capture

COMMAND = "sim"
HELP = "run a simulated tracker (pty serial port, SLCAN adapter...) until Ctrl-C"
DESCRIPTION = """\
Start the simulator of a device model (entry-point group mocapd.simulators) and print
where to connect on stdout, e.g. the pseudo-terminal to pass as --port to
`mocapd record` or to the daemon's config. Each model has its own options (see
`mocapd sim MODEL --help`). With --motion the simulated sensors are strapped on a
virtual performer playing the built-in warm-up or a BVH of the mocapd humanoid, and the
tracker axes and origin the live-mocap action needs are printed. With --replay the
device is a recorded capture of that model instead, served at the recorded pace
(--speed) and anchored to what the live host sends. The wire-fault options damage what a
serial device or SLCAN adapter transmits, live or replayed. Serves until Ctrl-C, SIGTERM
or --duration.

exit codes: 0 served and stopped cleanly, 1 the simulator failed or is unavailable,
2 bad usage or an unreadable capture or motion."""

log = logging.getLogger(__name__)

#: Options this command adds to every model (skipped where the simulator has its own).
_COMMON_DESTS = ("duration", "motion", "placement", "seconds", "noise_mm", "noise_deg",
                 "loop", "replay", "speed", "drop_rate", "insert_rate", "flip_rate",
                 "fault_seed", "stall", "unplug")
#: Options that need a wire (a pty serial port or SLCAN adapter) to act on.
_WIRE_DESTS = ("replay", "speed", "drop_rate", "insert_rate", "flip_rate", "fault_seed",
               "stall", "unplug")
_WIRE_DEFAULTS: dict[str, Any] = {"replay": None, "speed": 1.0, "drop_rate": 0.0,
                                  "insert_rate": 0.0, "flip_rate": 0.0, "fault_seed": 0,
                                  "stall": [], "unplug": []}
#: What ``mocapd sim --help`` says of each shipped simulator (a plugin's: its docstring).
_SUMMARIES = {
    "fastrak": "Polhemus FASTRAK on a pseudo-terminal",
    "flock": "Ascension Flock of Birds (birds, optional ERT) on a pseudo-terminal",
    "hydra": "Razer Hydra as an in-process HID double (no wire)",
    "liberty": "Polhemus LIBERTY on a pseudo-terminal",
    "xsens-can": "Xsens MTi sensors on CAN behind a simulated SLCAN adapter (a pty)",
}
#: Mounting seed of the performer's sensors (eval-mocap's default).
_MOUNT_SEED = 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    models = parser.add_subparsers(dest="model", metavar="MODEL", required=True)
    usable = registry.simulator_classes()
    unavailable = registry.unavailable_simulators()
    for model in sorted(set(usable) | set(unavailable)):
        cls = usable.get(model)
        text = _SUMMARIES.get(model) or (
            plain_text((cls.__doc__ or "").strip().splitlines()[0]) if cls and cls.__doc__
            else "")
        if cls is None:
            text = f"unavailable: {unavailable[model]}"
        sub = models.add_parser(model, help=text or f"simulated {model}", description=text)
        sub.set_defaults(_sim_class=cls, _sim_problem=unavailable.get(model), _own=set())
        if cls is None:
            continue
        try:
            cls.add_arguments(sub)
        except Exception as exc:  # a plugin bug must not break the whole CLI
            sub.set_defaults(_sim_class=None, _sim_problem=f"add_arguments failed: {exc!r}")
            continue
        sub.set_defaults(_own=_add_common(sub, has_wire=serves_a_wire(cls)))


def serves_a_wire(cls: type) -> bool:
    """Whether a simulator class serves a wire the fault options can damage: the hook is
    a ``faults=`` constructor keyword (a ``FaultInjector`` it hands to its
    ``PtySerialServer`` or ``SlcanAdapter``)."""
    try:
        return "faults" in inspect.signature(cls).parameters
    except (TypeError, ValueError):
        return False


def _add_common(sub: argparse.ArgumentParser, *, has_wire: bool) -> set[str]:
    """Add this command's options; returns the dests the simulator already had.

    Without a wire, the replay and wire-fault options are accepted but not listed, so
    that ``run`` refuses them with a clear message rather than argparse's."""
    own = {a.dest for a in sub._actions if a.dest in _COMMON_DESTS}
    motion_specs: list[tuple[str, tuple[str, ...], dict[str, Any]]] = [
        ("motion", ("--motion",), dict(default=None, metavar="warm_up|FILE.bvh",
                                       help="stream a virtual performer doing this motion: "
                                            "the built-in warm-up or a BVH of the mocapd "
                                            "humanoid (default: a still pose)")),
        ("placement", ("--placement",), dict(default="default-12", metavar="NAME",
                                             help="placement profile of the performer's "
                                                  "sensors (default default-12)")),
        ("seconds", ("--seconds",), dict(type=positive_seconds, default=20.0, metavar="S",
                                         help="length of the warm-up motion after its 2 s "
                                              "still start (default 20)")),
        ("noise_mm", ("--noise-mm",), dict(type=non_negative_float, default=0.0, metavar="MM",
                                           help="position noise of the performer's "
                                                "readings, standard deviation")),
        ("noise_deg", ("--noise-deg",), dict(type=non_negative_float, default=0.0, metavar="DEG",
                                             help="orientation noise, standard deviation")),
        ("loop", ("--loop",), dict(action="store_true",
                                   help="repeat the motion (default: hold its last pose)")),
    ]
    wire_specs: list[tuple[str, tuple[str, ...], dict[str, Any]]] = [
        ("replay", ("--replay",), dict(type=Path, default=None, metavar="FILE",
                                       help="serve this capture of the model instead of "
                                            "the simulated device")),
        ("speed", ("--speed",), dict(type=positive_or_inf, default=1.0,
                                     help="replay pace multiplier; inf: as fast as the "
                                          "host reads (default 1)")),
        ("drop_rate", ("--drop-rate",), dict(type=probability, default=0.0, metavar="P",
                                             help="wire fault: drop each byte with this "
                                                  "probability")),
        ("insert_rate", ("--insert-rate",), dict(type=probability, default=0.0, metavar="P",
                                                 help="wire fault: insert a random byte "
                                                      "before each byte with this "
                                                      "probability")),
        ("flip_rate", ("--flip-rate",), dict(type=probability, default=0.0, metavar="P",
                                             help="wire fault: flip a bit of each byte "
                                                  "with this probability")),
        ("fault_seed", ("--fault-seed",), dict(type=non_negative_int, default=0,
                                               help="seed of the wire faults (default 0)")),
        ("stall", ("--stall",), dict(action="append", default=[], metavar="AT:SECONDS",
                                     help="wire fault: the device goes silent at AT s "
                                          "after start, for SECONDS (repeatable)")),
        ("unplug", ("--unplug",), dict(action="append", default=[],
                                       metavar="AT[:SECONDS]",
                                       help="wire fault: unplug the cable at AT s, plug "
                                            "it back after SECONDS (repeatable)")),
    ]
    _add_specs(sub, [("duration", ("--duration",),
                      dict(type=positive_seconds, default=None, metavar="SECONDS",
                           help="stop after this many seconds (default: serve until "
                                "Ctrl-C)"))], own, sub)
    _add_specs(sub, motion_specs, own, sub.add_argument_group("virtual performer (mocapd sim)"))
    if has_wire:
        _add_specs(sub, wire_specs, own,
                   sub.add_argument_group("replay and wire faults (mocapd sim)"))
    else:
        for _dest, _flags, kwargs in wire_specs:
            kwargs["help"] = argparse.SUPPRESS
        _add_specs(sub, wire_specs, own, sub)
    return own


def _add_specs(sub: argparse.ArgumentParser,
               specs: list[tuple[str, tuple[str, ...], dict[str, Any]]], own: set[str],
               group: Any) -> None:
    for dest, flags, kwargs in specs:
        if dest in own:
            continue
        with contextlib.suppress(argparse.ArgumentError):  # a flag of the simulator's own
            group.add_argument(*flags, dest=dest, **kwargs)


def run(args: argparse.Namespace) -> int:
    cls = getattr(args, "_sim_class", None)
    if cls is None:
        return fail(f"simulator {args.model!r} is unavailable: {args._sim_problem}", 1)
    if not serves_a_wire(cls):
        asked = _wire_options_given(args)
        if asked:
            return fail(f"{', '.join(asked)}: the {args.model} simulator serves no wire "
                        "(no serial port or SLCAN adapter) to replay on or damage", 2)
    try:
        faults = _wire_faults(args)
    except ValueError as exc:
        return fail(str(exc), 2)
    replay = getattr(args, "replay", None)
    motion = getattr(args, "motion", None)
    if replay is not None and motion is not None:
        return fail("--motion and --replay exclude each other", 2)
    performer = None
    try:
        if replay is not None:
            sim: Any = _replay(args.model, replay, args.speed, faults)
        else:
            hooks: dict[str, Any] = {}
            if faults is not None:
                hooks["faults"] = faults.injector
            if motion is not None:
                performer = _performer(args)
                hooks["source"] = performer.source
            sim = _build(cls, args, hooks)
    except _BadCapture as exc:
        return fail(str(exc), 2)
    except (ValueError, TypeError, OSError) as exc:
        return fail(f"cannot set up the {args.model} simulator: {exc}", 2)
    try:
        sim.start()
    except OSError as exc:
        return fail(f"the {args.model} simulator could not start: {exc}", 1)
    if faults is not None:
        faults.schedule()
    stop = threading.Event()
    previous = _on_sigterm(stop)
    try:
        print(f"{args.model}: {sim.connection_info()}", flush=True)
        if performer is not None:
            print(f"{args.model}: {performer.describe()}", flush=True)
        print("serving; Ctrl-C to stop", file=sys.stderr, flush=True)
        with contextlib.suppress(KeyboardInterrupt):
            stop.wait(getattr(args, "duration", None))
    finally:
        _restore_sigterm(previous)
        sim.stop()
    return 0


def _wire_options_given(args: argparse.Namespace) -> list[str]:
    """The replay and wire-fault options set on the command line (for refusing them)."""
    return ["--" + dest.replace("_", "-") for dest in _WIRE_DESTS
            if getattr(args, dest, _WIRE_DEFAULTS[dest]) != _WIRE_DEFAULTS[dest]]


def _build(cls: type, args: argparse.Namespace, hooks: dict[str, Any]) -> Any:
    """``cls.from_args(args)``, with ``hooks`` added to the constructor call.

    A simulator's ``from_args`` maps its own options to its constructor's keywords; the
    keywords every simulator shares come from this command: ``source=`` (the performer)
    and, for those serving a wire, ``faults=`` (a ``FaultInjector`` they pass to their
    ``PtySerialServer`` or ``SlcanAdapter``). They are supplied through a subclass whose
    constructor adds them, so no simulator needs to know about this command's options.
    """
    if not hooks:
        return cls.from_args(args)

    def init_with_hooks(self: Any, *a: Any, **kw: Any) -> None:
        cls.__init__(self, *a, **{**kw, **hooks})

    hooked = type(cls.__name__, (cls,), {"__init__": init_with_hooks,
                                         "__module__": cls.__module__,
                                         "__qualname__": cls.__qualname__,
                                         "__doc__": cls.__doc__})
    return hooked.from_args(args)


# -- the virtual performer ---------------------------------------------------------------


@dataclass
class _Performer:
    """A ``VirtualPerformer`` source and what a host must configure to track it."""

    source: Any
    motion: str
    seconds: float
    placement: str
    tracker_axes: tuple[str, str, str]
    tracker_origin: tuple[float, float, float]

    def describe(self) -> str:
        axes = ",".join(self.tracker_axes)
        origin = ",".join(f"{v:g}" for v in self.tracker_origin)
        return (f"performer: {self.motion} ({self.seconds:.1f} s, still reference posture "
                f"first), {self.source.sensor_count} sensors in the order of placement "
                f"{self.placement}; live-mocap tracker_axes={axes} "
                f"tracker_origin={origin}")


def _performer(args: argparse.Namespace) -> _Performer:
    """The virtual performer ``--motion`` asks for (ValueError: bad motion or option)."""
    import numpy as np

    from mocapd.evaluation.ground_truth import (
        TRANSMITTER_AXES,
        TRANSMITTER_ORIGIN,
        rig_performer,
        with_reference_start,
    )
    from mocapd.evaluation.motions import warm_up
    from mocapd.evaluation.segment_poses import segment_poses
    from mocapd.io.bvh import BvhError, clip_to_posture_frames, read_bvh
    from mocapd.mocap.placement import load_profile
    from mocapd.models.humanoid import build_humanoid
    from mocapd.simulators.source import TrackSource

    if args.noise_mm < 0 or args.noise_deg < 0:
        raise ValueError("--noise-mm and --noise-deg must be >= 0")
    skeleton = build_humanoid()
    if args.motion == "warm_up":
        if not args.seconds > 0:
            raise ValueError(f"--seconds must be > 0, not {args.seconds}")
        times, dof, gm = warm_up(skeleton, seconds=args.seconds)
    else:
        try:
            clip = read_bvh(args.motion)
            dof, gm = clip_to_posture_frames(clip, skeleton)
        except (BvhError, OSError) as exc:
            raise ValueError(f"--motion {args.motion}: {exc}") from exc
        if len(dof) < 1:
            raise ValueError(f"--motion {args.motion}: no frames")
        times, dof, gm = with_reference_start(skeleton, clip.frame_time * np.arange(len(dof)),
                                              dof, gm)
    profile = load_profile(args.placement)
    seg_pos, seg_quat = segment_poses(skeleton, dof, gm, profile.segments)
    track = TrackSource(times, seg_pos, seg_quat, loop=args.loop)
    source = rig_performer(track, len(profile.segments), seed=_MOUNT_SEED,
                           position_noise_mm=args.noise_mm,
                           orientation_noise_deg=args.noise_deg)
    return _Performer(source, args.motion, float(times[-1] - times[0]), profile.name,
                      tuple(TRANSMITTER_AXES), tuple(TRANSMITTER_ORIGIN))


# -- replay and wire faults --------------------------------------------------------------


class _BadCapture(Exception):
    pass


@dataclass
class _WireFaults:
    """A ``FaultInjector`` and the stalls and unplugs to schedule, in seconds from start."""

    injector: Any
    stalls: list[tuple[float, float]]
    unplugs: list[tuple[float, float | None]]

    def schedule(self) -> None:
        """Put the start-relative stalls and unplugs on the server clock."""
        now = time.monotonic()
        for at, length in self.stalls:
            self.injector.stall(length, now + at)
        for at, length in self.unplugs:
            self.injector.unplug(now + at, length)


def _wire_faults(args: argparse.Namespace) -> _WireFaults | None:
    """The wire faults the options ask for, or None."""
    rates = {k: float(getattr(args, k, 0.0) or 0.0)
             for k in ("drop_rate", "insert_rate", "flip_rate")}
    stall_args: list[str] = getattr(args, "stall", None) or []
    unplug_args: list[str] = getattr(args, "unplug", None) or []
    if not any(rates.values()) and not stall_args and not unplug_args:
        return None
    from mocapd.simulators.faults import FaultInjector

    stalls = [_times(s, "--stall", need_two=True) for s in stall_args]
    unplugs = [_times(s, "--unplug", need_two=False) for s in unplug_args]
    injector = FaultInjector(**rates, seed=int(getattr(args, "fault_seed", 0) or 0))
    return _WireFaults(injector, [(a, float(b or 0.0)) for a, b in stalls], unplugs)


def _times(text: str, option: str, *, need_two: bool) -> tuple[float, float | None]:
    at, sep, seconds = text.partition(":")
    try:
        start = float(at)
        length = float(seconds) if sep else None
    except ValueError:
        raise ValueError(f"{option} {text!r}: expected AT:SECONDS in seconds") from None
    if need_two and length is None:
        raise ValueError(f"{option} {text!r}: expected AT:SECONDS")
    if start < 0 or (length is not None and length < 0):
        raise ValueError(f"{option} {text!r}: times must be >= 0")
    return start, length


class _SerialReplay:
    """A serial capture served on a pty (``SerialReplayDevice`` + ``PtySerialServer``)."""

    def __init__(self, capture: Capture, speed: float, faults: _WireFaults | None) -> None:
        from mocapd.simulators.pty_server import PtySerialServer
        from mocapd.simulators.replay import SerialReplayDevice

        self.source = capture.path
        self.device = SerialReplayDevice(capture.reader, speed=speed)
        self.faults = faults
        self.server = PtySerialServer(self.device, faults=faults and faults.injector,
                                      link_name="ttyREPLAY")

    def start(self) -> _SerialReplay:
        self.server.start()
        return self

    def stop(self) -> None:
        self.server.stop()

    def connection_info(self) -> str:
        return (f"serial port: {self.server.path} (replay of {self.source}: "
                f"{self.device.device_bytes} device bytes at {self.device.baudrate} baud)")


class _CanReplay:
    """A CAN capture served by a simulated SLCAN adapter on a pty."""

    def __init__(self, capture: Capture, speed: float, faults: _WireFaults | None) -> None:
        from mocapd.simulators.replay import CanReplayBus
        from mocapd.simulators.slcan import SlcanAdapter

        self.source = capture.path
        self.bus = CanReplayBus(capture.reader, speed=speed)
        self.adapter = SlcanAdapter(self.bus, faults=faults and faults.injector,
                                    link_name="ttySLCANREPLAY")

    def start(self) -> _CanReplay:
        self.adapter.start()
        return self

    def stop(self) -> None:
        self.adapter.stop()

    def connection_info(self) -> str:
        return (f"slcan serial port: {self.adapter.path} (python-can interface=slcan, "
                f"bitrate={self.bus.bitrate}; replay of {self.source})")


def _replay(model: str, path: Path, speed: float, faults: _WireFaults | None) -> Any:
    from mocapd.drivers.capture import CaptureError, read_capture

    if not (speed > 0 or math.isinf(speed)):
        raise _BadCapture(f"--speed must be > 0, not {speed}")
    try:
        capture = read_capture(path)
    except CaptureError as exc:
        raise _BadCapture(str(exc)) from exc
    if capture.format == "raw":
        raise _BadCapture(f"{path}: not a capture (`mocapd sim --replay` serves .mcr "
                          "captures and CAN logs: .log, .asc)")
    if capture.transport == "hid":
        raise _BadCapture(f"{path}: a hid capture; `mocapd sim --replay` serves serial and "
                          "CAN captures (HID replays run in-process through the hid double)")
    if capture.header is not None and capture.header.device_model != model:
        raise _BadCapture(f"{path}: a capture of {capture.header.device_model!r}, "
                          f"not {model!r}")
    try:
        if capture.transport == "can":
            return _CanReplay(capture, speed, faults)
        return _SerialReplay(capture, speed, faults)
    except (ValueError, OSError) as exc:
        raise _BadCapture(f"{path}: cannot replay: {exc}") from exc


def _on_sigterm(stop: threading.Event) -> Any:
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, lambda signum, frame: stop.set())


def _restore_sigterm(previous: Any) -> None:
    if previous is not None:
        signal.signal(signal.SIGTERM, previous)
