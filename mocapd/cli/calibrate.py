"""``mocapd calibrate``: take a live-mocap calibration from a device and save it."""

from __future__ import annotations

import argparse
import queue
import sys
import time
from pathlib import Path
from typing import Any

from mocapd.cli._common import (
    fail,
    finite_float,
    folder_problem,
    non_negative_float,
    open_failure,
    positive_float,
    positive_seconds,
    replaced_whole,
)
from mocapd.cli.decode import add_device_selection, add_model_options
from mocapd.cli.record import add_link_options, resolve_reachable_device

COMMAND = "calibrate"
HELP = "take a live-mocap calibration (performer still in the reference posture) and save it"
DESCRIPTION = """\
Connects to a tracker, counts down while the performer takes the reference posture
(standing upright facing the world's forward direction, arms hanging down the sides,
palms to the thighs), waits until every sensor is valid and still, averages a window and
writes the sensor-to-segment rotations to --out. Prints progress while it waits (which
sensor is missing or moving) and the residual of each sensor at the end.
With --simulate, a simulated rig of the device family stands in for the performer.
An existing calibration at --out is updated (replaced whole: a crash leaves the old one),
as the daemon updates its agents' calibration files; another file there is kept unless
--overwrite is given. Both are checked before the device is opened.

exit codes: 0 calibrated and saved, 1 the device or the calibration failed (timeout,
performer never still), 2 bad usage."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    add_device_selection(parser)
    add_link_options(parser)
    parser.add_argument("--simulate", action="store_true",
                        help="calibrate against the family's simulated rig (no hardware)")
    parser.add_argument("--out", required=True, type=Path, metavar="FILE",
                        help="calibration file to write (JSON); an existing calibration "
                             "is updated")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing --out that is not a mocapd calibration")
    parser.add_argument("--placement", default="default-12",
                        help="placement profile: shipped name or TOML file (default-12)")
    parser.add_argument("--tracker-axes", default=None, metavar="AXES",
                        help="the tracker's x,y,z axes in world terms, e.g. +z,-x,-y "
                             "(default +x,+y,+z; with --simulate the simulated "
                             "transmitter's)")
    parser.add_argument("--tracker-origin", default=None, metavar="X,Y,Z",
                        help="the transmitter's position in the world, metres (default "
                             "0,0,0; with --simulate the simulated transmitter's)")
    parser.add_argument("--heading", type=finite_float, default=0.0,
                        help="the performer's facing direction in degrees about Y (0 = +Z)")
    parser.add_argument("--countdown", type=non_negative_float, default=5.0,
                        help="seconds to take the posture before collecting (default 5)")
    parser.add_argument("--window", type=positive_float, default=1.0,
                        help="seconds everything must be still (default 1)")
    parser.add_argument("--still-deg", type=positive_float, default=2.0,
                        help="largest orientation spread over the window, degrees")
    parser.add_argument("--still-mm", type=positive_float, default=10.0,
                        help="largest position spread over the window, millimetres")
    parser.add_argument("--timeout", type=positive_seconds, default=60.0,
                        help="give up after this many seconds of collecting (default 60)")
    add_model_options(parser)


def _numbers(text: str, count: int, option: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"{option} takes {count} comma-separated numbers, got {text!r}") from None
    if len(values) != count:
        raise ValueError(f"{option} takes {count} comma-separated numbers, got {text!r}")
    return values


def run(args: argparse.Namespace) -> int:
    import math

    from mocapd.animation.agent import Agent
    from mocapd.drivers.device import Device, DeviceState
    from mocapd.models.humanoid import build_humanoid

    problem = out_problem(args.out, args.overwrite)
    if problem:
        return fail(f"--out: {problem}", 2)
    _default_transmitter(args)
    try:
        origin = _numbers(args.tracker_origin, 3, "--tracker-origin")
    except ValueError as exc:
        return fail(str(exc), 2)
    rig: Any = None
    if not args.simulate:
        # the device and its port first: a usage error is answered before the agent
        # (and its compiled kinematics) is built
        resolved = resolve_reachable_device(args)
        if isinstance(resolved, int):
            return resolved
        cls, settings, link = resolved
    skeleton = build_humanoid()
    agent = Agent("performer", skeleton)
    name = args.name or args.device
    try:
        action = agent.create_action(
            "live-mocap", "live", placement=args.placement, devices=[name],
            tracker_axes=args.tracker_axes.split(","), tracker_origin=origin,
            heading=math.radians(args.heading))
    except ValueError as exc:
        return fail(str(exc), 2)

    if args.simulate:
        rig, link, cls, settings = _simulated(args, skeleton, action)
        if isinstance(rig, int):
            return rig
    frames: queue.SimpleQueue[Any] = queue.SimpleQueue()
    device = Device(cls(name, settings), link, frames.put)
    device.start()
    try:
        print(f"connecting to {args.device} ...", file=sys.stderr)
        deadline = time.monotonic() + 60.0
        while not device.wait_for_state(DeviceState.STREAMING, 0.25):
            failure = open_failure(device)
            if failure:
                return fail(failure, 1)
            if time.monotonic() > deadline:
                return fail(f"{args.device} did not start streaming ({device.stats().state})")
        if rig is not None:
            rig.clock.arm()
        _countdown(args.countdown)
        calibrator = action.calibrate(window_s=args.window, still_deg=args.still_deg,
                                      still_mm=args.still_mm)
        deadline = time.monotonic() + args.timeout
        tty = sys.stderr.isatty()
        shown = ""
        while calibrator.result is None:
            if time.monotonic() > deadline:
                return fail(f"no still window in {args.timeout:.0f} s: "
                            f"{calibrator.status.reason or calibrator.status.state}")
            try:
                frame = frames.get(timeout=0.5)
            except queue.Empty:
                continue
            action.feed(frame)
            status = calibrator.status
            if tty:
                line = f"{status.state} {100 * status.progress:3.0f}%  {status.reason}"
                if line != shown:
                    print("\r\033[K" + line[:160], end="", file=sys.stderr, flush=True)
            else:  # a log, not an animation: one line per change of state or reason
                line = f"{status.state}: {status.reason}" if status.reason else status.state
                if line != shown:
                    print(line, file=sys.stderr, flush=True)
            shown = line
        if tty:
            print(file=sys.stderr)
    finally:
        device.stop()
        if rig is not None:
            rig.stop()
    result = calibrator.result
    try:
        with replaced_whole(args.out) as part:
            result.save(part)
    except OSError as exc:
        return fail(f"cannot write {args.out}: {exc.strerror or exc}")
    print(f"calibrated {len(result.segments)} sensors from {result.samples} samples "
          f"-> {args.out}")
    print(f"{'sensor':<14} {'spread deg':>10} {'spread mm':>10}")
    for seg, ang, pos in zip(result.segments, result.angular_residual_deg,
                             result.position_residual_mm, strict=True):
        print(f"{seg:<14} {ang:10.3f} {pos:10.2f}")
    if result.pelvis_height is not None:
        print(f"pelvis height: {result.pelvis_height:.3f} m")
    return 0


def out_problem(out: Path, overwrite: bool) -> str | None:
    """Why ``--out`` cannot be written, or None: a calibration file there is updated in
    place (re-running a calibration is the usual way to refresh it), any other file is
    kept unless ``overwrite``; no folder to write in."""
    if out.exists() and not out.is_file():
        return f"{out} is not a file"
    if out.exists() and not overwrite and not _is_calibration(out):
        return f"{out} exists and is not a mocapd calibration (use --overwrite)"
    return folder_problem(out)


def _is_calibration(path: Path) -> bool:
    """Whether ``path`` holds a mocapd calibration (of any version)."""
    import json

    from mocapd.mocap.calibration import CALIBRATION_FORMAT

    try:
        with open(path, "rb") as f:
            data = json.loads(f.read(16 << 20))
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and data.get("format") == CALIBRATION_FORMAT


def _default_transmitter(args: argparse.Namespace) -> None:
    """Fill in the tracker axes and origin not typed: the simulated transmitter's with
    --simulate (the rig's pose is known), else the identity at the world's origin."""
    if args.simulate:
        from mocapd.evaluation.ground_truth import TRANSMITTER_AXES, TRANSMITTER_ORIGIN

        axes, origin = ",".join(TRANSMITTER_AXES), ",".join(f"{v:g}" for v in
                                                            TRANSMITTER_ORIGIN)
    else:
        axes, origin = "+x,+y,+z", "0,0,0"
    if args.tracker_axes is None:
        args.tracker_axes = axes
    if args.tracker_origin is None:
        args.tracker_origin = origin


def _countdown(seconds: float) -> None:
    tty = sys.stderr.isatty()
    remaining = float(seconds)
    while remaining > 0:
        text = f"take the reference posture: {remaining:.0f} ..."
        if tty:
            print("\r\033[K" + text, end="", file=sys.stderr, flush=True)
        else:
            print(text, file=sys.stderr, flush=True)
        step = min(1.0, remaining)
        time.sleep(step)
        remaining -= step
    print(("\r\033[K" if tty else "") + "stand still", file=sys.stderr)


def _simulated(args: argparse.Namespace, skeleton: Any, action: Any) -> tuple[Any, ...]:
    """A rig of the device family whose performer stands in the reference posture."""
    from mocapd.drivers.registry import get_driver
    from mocapd.evaluation.ground_truth import TRANSMITTER_AXES, TRANSMITTER_ORIGIN, rig_performer
    from mocapd.evaluation.rigs import start_rig
    from mocapd.evaluation.segment_poses import segment_poses
    from mocapd.simulators.source import StaticSource

    if args.tracker_axes != ",".join(TRANSMITTER_AXES):
        print(f"--simulate: the simulated transmitter has axes {','.join(TRANSMITTER_AXES)} "
              f"at {TRANSMITTER_ORIGIN}; --tracker-axes {args.tracker_axes} gives a "
              "calibration of another set-up (leave it out to use the simulated one)",
              file=sys.stderr)
    pos, quat = segment_poses(skeleton, skeleton.rest_dof[None], skeleton.rest_gm[None],
                              action.profile.segments)
    performer = rig_performer(StaticSource(pos[0], quat[0]), len(action.profile.segments),
                              seed=1, orientation_noise_deg=0.05, position_noise_mm=0.2)
    try:
        rig = start_rig(args.device, performer)
    except ValueError as exc:
        return (fail(str(exc), 2),)
    d = rig.devices[0]
    return rig, d.link, get_driver(d.model), d.settings
