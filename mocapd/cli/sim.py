"""``mocapd sim``: run a simulated device (or replay a capture) and serve it until Ctrl-C."""

from __future__ import annotations

import argparse
import contextlib
import inspect
import json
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
    did_you_mean,
    fail,
    finite_float,
    non_negative_float,
    non_negative_int,
    plain_text,
    positive_or_inf,
    positive_seconds,
    probability,
)
from mocapd.drivers import registry

if TYPE_CHECKING:
    import numpy as np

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
_COMMON_DESTS = ("duration", "print_config", "link", "motion", "placement", "seconds",
                 "noise_mm", "noise_deg", "loop", "replay", "speed", "drop_rate",
                 "insert_rate", "flip_rate", "fault_seed", "stall", "unplug")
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
        for action in sub._actions:  # a simulator's plain float options: NaN and inf too
            if action.type is float:
                action.type = finite_float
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
    config_specs: list[tuple[str, tuple[str, ...], dict[str, Any]]] = [
        ("print_config", ("--print-config",), dict(action="store_true",
                                                   help="print a mocapd run config for what "
                                                        "is served (the device, and with "
                                                        "--motion the live-mocap agent) "
                                                        "instead of where to connect")),
        ("link", ("--link",), dict(type=Path, default=None, metavar="PATH",
                                   help="also make PATH a symlink to the served port, a "
                                        "path a config can name beforehand (removed at "
                                        "exit)")),
    ]
    _add_specs(sub, config_specs, own, sub.add_argument_group("daemon config (mocapd sim)"))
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


# -- a daemon config for what is served (--print-config, --link) -----------------------


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return json.dumps(str(value))  # a TOML basic string


def _number_or_text(value: Any) -> Any:
    text = str(value)
    return int(text) if text.isdigit() else text


def _table(name: str, values: dict[str, Any]) -> list[str]:
    return [name] + [f"{k} = {_toml(v)}" for k, v in values.items()]


def _serial_settings(model: str, sim: Any, args: argparse.Namespace,
                     port: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """(link, settings) of a daemon device for a serial simulator."""
    device = sim.device
    if model == "flock":
        settings: dict[str, Any] = {"birds": int(device.birds), "ert": bool(device.ert)}
        return {"port": port, "baudrate": int(args.baudrate)}, settings
    # Polhemus: the driver's reset waits fitted to the simulator's reset delay.
    settings = {"stations": int(device.plugged), "char_gap": 0.05,
                "reset_wait": round(float(device.reset_delay_s) + 0.5, 3), "silence": 0.1}
    if model == "liberty":
        settings = {"model": device.model, **settings}
    return {"port": port, "baudrate": int(device.baudrate)}, settings


def device_section(model: str, sim: Any, args: argparse.Namespace,
                   port: str | None = None) -> list[str]:
    """The ``[[devices]]`` section of a daemon config for the simulator ``sim`` serves
    (``port``: the path to name, default its own); ValueError for one a daemon in
    another process cannot open (the Hydra's in-process HID double)."""
    if model == "xsens-can":
        link: dict[str, Any] = {"interface": "slcan", "channel": port or sim.path,
                                "bitrate": int(sim.bus.bitrate), "sleep_after_open": 0}
        settings: dict[str, Any] = {"sensors": len(sim.nodes), "base_id": int(args.base_id),
                                    "id_stride": int(args.id_stride), "id_map": args.id_map,
                                    "quat_scale": _number_or_text(args.quat_scale)}
    elif model in ("flock", "fastrak", "liberty"):
        link, settings = _serial_settings(model, sim, args, port or sim.path)
    else:
        # No wire another process can open (the Hydra's HID double): the daemon starts
        # the simulator itself, with these options.
        settings = _IN_PROCESS_SETTINGS.get(model, {})
        return [*_table("[[devices]]", {"name": model, "model": model}),
                *(_table("[devices.settings]", settings) if settings else []),
                *_table("[devices.simulate]", simulate_table(args))]
    head: dict[str, Any] = {"name": model, "model": model}
    if model == "flock":
        head["short_waits"] = True  # the flock's preset for a device that answers at once
    return [*_table("[[devices]]", head),
            *_table("[devices.link]", link), *_table("[devices.settings]", settings)]


#: Driver settings for an in-process simulator: the simulated Hydra base answers at once
#: and sends the performer's positions as they are, with no magnetic point symmetry to
#: resolve (the docked left/right guess would mirror two sensors on the same side).
_IN_PROCESS_SETTINGS: dict[str, dict[str, Any]] = {
    "hydra": {"initial_wait": 0.2, "hemisphere_tracking": False}}


def simulate_table(args: argparse.Namespace) -> dict[str, Any]:
    """The ``[devices.simulate]`` table that has ``mocapd run`` start the simulator
    ``args`` describe: the model's own options and, with ``--motion``, the performer's
    (a placement file as its absolute path)."""
    cls = getattr(args, "_sim_class", None)
    probe = argparse.ArgumentParser(add_help=False)
    if cls is not None:
        cls.add_arguments(probe)
    dests = [a.dest for a in probe._actions if a.dest not in _COMMON_DESTS]
    if getattr(args, "motion", None) is not None:
        dests += ["motion", "placement", "loop", "noise_mm", "noise_deg"]
        if args.motion == "warm_up":
            dests.append("seconds")
    table: dict[str, Any] = {}
    for dest in dests:
        value = getattr(args, dest, None)
        if dest == "placement":
            as_file = Path(value)
            value = str(as_file.resolve()) if as_file.is_file() else value
        elif dest == "motion" and value != "warm_up":
            value = str(Path(value).resolve())
        elif dest in ("noise_mm", "noise_deg") and not value:
            continue
        if value is not None:
            table[dest] = str(value) if isinstance(value, Path) else value
    return table


def print_config(model: str, sim: Any, args: argparse.Namespace, performer: Any,
                 port: str | None) -> None:
    """A whole ``mocapd run`` config on stdout for what is served: the device and, with
    --motion, an agent whose live-mocap action tracks the performer (tracker axes and
    origin of the simulated transmitter); where to connect as comments."""
    where = (f"# mocapd sim {model}: {sim.connection_info()}" if serves_a_wire(args._sim_class)
             else f"# mocapd sim {model}: an in-process simulator, started by mocapd run "
                  "itself ([devices.simulate])")
    lines = [where,
             "# mocapd run --config THIS_FILE; then mocapd ctl calibrate performer while the",
             "# performer stands still in the reference posture (see docs/cli.md)", "",
             *device_section(model, sim, args, port), ""]
    if performer is not None:
        lines += [f"# {performer.describe()}",
                  *_table("[[agents]]", {"name": "performer"}),
                  *_table("[agents.skeleton]", {"type": "humanoid"}), "",
                  *_table("[[agents.actions]]", {"kind": "live-mocap", "name": "live",
                                                 "start": True}),
                  *_table("[agents.actions.params]", {
                      "devices": [model], "placement": performer.placement_ref,
                      "tracker_axes": list(performer.tracker_axes),
                      "tracker_origin": [float(v) for v in performer.tracker_origin]}), ""]
    print("\n".join(lines), flush=True)


class _StableLink:
    """``--link PATH``: a symlink at a path of the user's choosing to the served port, so
    a config can name it before the simulator starts."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def make(self, target: str) -> None:
        if self.path.is_symlink():
            self.path.unlink()  # a previous run's
        elif self.path.exists():
            raise OSError(f"--link {self.path}: exists and is not a symlink")
        self.path.symlink_to(target)

    def remove(self) -> None:
        with contextlib.suppress(OSError):
            if self.path.is_symlink():
                self.path.unlink()


class SimSetupError(Exception):
    """A simulator that cannot be set up from its options (``code``: the exit code)."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code


@dataclass
class BuiltSimulator:
    """A simulator built from ``mocapd sim MODEL`` options, not started yet."""

    sim: Any
    #: the virtual performer it serves (``--motion``), or None
    performer: _Performer | None
    #: the wire faults to schedule once it is started, or None
    faults: _WireFaults | None
    #: whether it replays a capture (``--replay``)
    replay: bool


def model_parser(model: str) -> argparse.ArgumentParser | None:
    """The parser of ``mocapd sim MODEL`` (None for an unregistered model): its actions
    are the options a simulator of that model takes, with their types and defaults."""
    parser = argparse.ArgumentParser(prog="mocapd sim")
    add_arguments(parser)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices.get(model)
    return None


def build_simulator(model: str, args: argparse.Namespace) -> BuiltSimulator:
    """The simulator ``args`` (``mocapd sim MODEL``'s namespace) describe: the model's
    own, strapped on a virtual performer with ``--motion``, or a capture's replay, with
    the wire faults asked for. ``SimSetupError`` for bad options or an unreadable
    capture or motion."""
    cls = getattr(args, "_sim_class", None)
    if cls is None:
        raise SimSetupError(f"simulator {model!r} is unavailable: "
                            f"{getattr(args, '_sim_problem', None)}", 1)
    if not serves_a_wire(cls):
        asked = _wire_options_given(args)
        if asked:
            raise SimSetupError(f"{', '.join(asked)}: the {model} simulator serves no wire "
                                "(no serial port or SLCAN adapter) to replay on or damage")
    try:
        faults = _wire_faults(args)
    except ValueError as exc:
        raise SimSetupError(str(exc)) from None
    replay = getattr(args, "replay", None)
    motion = getattr(args, "motion", None)
    if replay is not None and motion is not None:
        raise SimSetupError("--motion and --replay exclude each other")
    performer = None
    try:
        if replay is not None:
            sim: Any = _replay(model, replay, args.speed, faults)
        else:
            hooks: dict[str, Any] = {}
            if faults is not None:
                hooks["faults"] = faults.injector
            if motion is not None:
                performer = _performer(args)
                hooks["source"] = performer.source
            sim = _build(cls, args, hooks)
    except _BadCapture as exc:
        raise SimSetupError(str(exc)) from None
    except (ValueError, TypeError, OSError) as exc:
        raise SimSetupError(f"cannot set up the {model} simulator: {exc}") from None
    return BuiltSimulator(sim, performer, faults, replay is not None)


def performer_warnings(model: str, args: argparse.Namespace, built: BuiltSimulator
                       ) -> list[str]:
    """The warnings about a performer the simulator cannot serve well (clipping, fewer
    sensors served than placed)."""
    if built.performer is None:
        return []
    found = (clip_warning(model, args, built.performer),
             coverage_warning(model, built.sim, built.performer))
    return [w for w in found if w]


def run(args: argparse.Namespace) -> int:
    cls = getattr(args, "_sim_class", None)
    try:
        built = build_simulator(args.model, args)
    except SimSetupError as exc:
        return fail(str(exc), exc.code)
    sim, performer, faults, replay = built.sim, built.performer, built.faults, built.replay
    if args.print_config and not serves_a_wire(cls) and not getattr(args, "link", None):
        # Nothing another process could open: the config has mocapd run start its own.
        print_config(args.model, sim, args, performer, None)
        for warning in performer_warnings(args.model, args, built):
            print(f"mocapd sim {args.model}: {warning}", file=sys.stderr, flush=True)
        return 0
    link = _StableLink(args.link) if getattr(args, "link", None) else None
    if (args.print_config or link) and not serves_a_wire(cls):
        return fail(f"--link: the {args.model} simulator serves no wire a daemon in "
                    "another process can open (an in-process double; --print-config "
                    "prints a config whose mocapd run starts it)", 2)
    if args.print_config and replay:
        return fail("--print-config describes a simulator; a replay's settings are in its "
                    "capture header", 2)
    try:
        sim.start()
    except OSError as exc:
        return fail(f"the {args.model} simulator could not start: {exc}", 1)
    stop = threading.Event()
    previous = _on_sigterm(stop)
    try:
        if link is not None:
            try:
                link.make(_served_path(sim))
            except OSError as exc:
                return fail(f"--link {args.link}: {exc.strerror or exc}", 1)
        if faults is not None:
            faults.schedule()
        if args.print_config:
            print_config(args.model, sim, args, performer,
                         str(link.path) if link is not None else None)
        else:
            print(f"{args.model}: {sim.connection_info()}", flush=True)
            if link is not None:
                print(f"{args.model}: stable path {link.path} -> {_served_path(sim)}",
                      flush=True)
            if performer is not None:
                print(f"{args.model}: {performer.describe()}", flush=True)
        for warning in performer_warnings(args.model, args, built):
            print(f"mocapd sim {args.model}: {warning}", file=sys.stderr, flush=True)
        print("serving; Ctrl-C to stop", file=sys.stderr, flush=True)
        with contextlib.suppress(KeyboardInterrupt):
            stop.wait(getattr(args, "duration", None))
    finally:
        _restore_sigterm(previous)
        if link is not None:
            link.remove()
        sim.stop()
    return 0


def _served_path(sim: Any) -> str | None:
    """The tty path a host opens (a serial port, an slcan adapter), None for none."""
    for owner in (sim, getattr(sim, "server", None), getattr(sim, "adapter", None)):
        try:
            path = getattr(owner, "path", None) if owner is not None else None
        except RuntimeError:  # not started yet: it has one once started
            return "(not started)"
        if isinstance(path, str | Path):
            return str(path)
    return None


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
    #: the largest distance from the transmitter along one of its axes, metres
    reach_m: float = 0.0
    #: how a config names the placement: its name, or the absolute path of its file
    placement_ref: str = ""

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
        if not Path(args.motion).exists():
            hint = did_you_mean(str(args.motion), ["warm_up"])
            raise ValueError(f"--motion {args.motion}: no such BVH file"
                             f"{hint or ' (the built-in motion is warm_up)'}")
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
    if args.loop:
        times, seg_pos, seg_quat = closed_loop(times, seg_pos, seg_quat)
    track = TrackSource(times, seg_pos, seg_quat, loop=args.loop)
    source = rig_performer(track, len(profile.segments), seed=_MOUNT_SEED,
                           position_noise_mm=args.noise_mm,
                           orientation_noise_deg=args.noise_deg)
    # The transmitter's axes are the world's permuted, so its per-axis distances are
    # the world offsets' components.
    reach = float(np.abs(seg_pos - np.asarray(TRANSMITTER_ORIGIN)).max())
    as_file = Path(args.placement)
    ref = str(as_file.resolve()) if as_file.is_file() else profile.name
    return _Performer(source, args.motion, float(times[-1] - times[0]), profile.name,
                      tuple(TRANSMITTER_AXES), tuple(TRANSMITTER_ORIGIN), reach, ref)


#: how long a looped motion that ends away from its start takes to return to it
RETURN_S = 1.0


def closed_loop(times: np.ndarray, position: np.ndarray, orientation: np.ndarray,
                seconds: float = RETURN_S) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sensor track ``(times (T,), position (T, N, 3), orientation (T, N, 4))`` with a
    return leg of ``seconds`` appended when its last pose is not its first, so a looped
    replay wraps without a jump (the warm-up ends a few centimetres from where it began:
    repeated as is, each lap's seam moves the sensors faster than a body can, and the
    daemon's plausibility stage rejects those readings). The leg eases from the last
    pose to the first (smoothstep, positions linear, orientations normalised-linear
    along the short way); its last sample is the first pose, which the loop repeats."""
    import numpy as np

    short_way = np.where(np.sum(orientation[0] * orientation[-1], axis=-1) < 0, -1.0, 1.0)
    first_q = orientation[0] * short_way[..., None]
    if (np.abs(position[-1] - position[0]).max() < 1e-6
            and np.abs(first_q - orientation[-1]).max() < 1e-6) or len(times) < 2:
        return times, position, orientation
    step = float(np.median(np.diff(times)))
    n = max(round(seconds / step), 1)
    u = np.arange(1, n + 1) / n
    ease = (u * u * (3 - 2 * u))[:, None, None]
    leg_pos = position[-1] + ease * (position[0] - position[-1])
    leg_q = (1 - ease) * orientation[-1] + ease * first_q
    leg_q /= np.linalg.norm(leg_q, axis=-1, keepdims=True)
    leg_t = times[-1] + step * np.arange(1, n + 1)
    return (np.concatenate([times, leg_t]), np.concatenate([position, leg_pos]),
            np.concatenate([orientation, leg_q]))


def _served_sensors(model: str, sim: Any) -> int | None:
    """How many sensors a simulator serves (a Polhemus its stations, an Xsens bus its
    nodes, a flock its birds)."""
    device = getattr(sim, "device", None)
    for value in (getattr(device, "plugged", None), getattr(device, "birds", None),
                  len(getattr(sim, "nodes", ())) or None, getattr(sim, "sensor_count", None)):
        if value is not None:
            return int(value)
    return None


def coverage_warning(model: str, sim: Any, performer: _Performer) -> str | None:
    """The warning for a simulator serving fewer sensors than the placement has: a
    live-mocap action on that placement never calibrates."""
    served = _served_sensors(model, sim)
    wanted = int(performer.source.sensor_count)
    if served is None or served >= wanted:
        return None
    return (f"warning: {served} of placement {performer.placement}'s {wanted} sensors are "
            f"served; a live-mocap action on it waits for all of them to calibrate: give "
            f"a placement of {served} (--placement FILE, e.g. "
            f"{_SMALL_PLACEMENTS.get(model, 'examples/sim/fastrak-trunk-placement.toml')})")


#: A placement file of as many sensors as a small simulator serves.
_SMALL_PLACEMENTS = {"hydra": "examples/hydra-trunk-placement.toml"}


#: A flock without an ERT measures positions up to 36 inches along each axis.
_FLOCK_SCALE_M = 36 * 0.0254


def clip_warning(model: str, args: argparse.Namespace, performer: _Performer) -> str | None:
    """The warning for a flock performer whose positions go beyond the 36-inch scale."""
    if model != "flock" or getattr(args, "ert", False) or performer.reach_m <= _FLOCK_SCALE_M:
        return None
    return (f"warning: the performer's positions reach {performer.reach_m:.2f} m from the "
            f"transmitter along an axis, beyond the 36-inch ({_FLOCK_SCALE_M:.2f} m) full "
            "scale of a flock without an extended range transmitter: they will clip; "
            "add --ert (144-inch scale)")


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
