"""``mocapd eval-mocap``: live mocap against ground truth through a simulated rig."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from mocapd.cli._common import (
    fail,
    figure_problem,
    new_output_problem,
    non_negative_float,
    positive_seconds,
    replaced_whole,
    write_text_whole,
)

COMMAND = "eval-mocap"
HELP = "compare live mocap with a known motion played through a simulated device"
DESCRIPTION = """\
Drives the simulators' virtual performer with a motion of the humanoid (a BVH made by
`mocapd animate`, or the built-in warm-up), streams it through a device family's
simulator and the real driver stack, calibrates the live-mocap action on the still start,
and prints per joint and per segment how far the reconstruction is from the motion.
Every joint is listed with its status (sensed, shared, unobservable, uncovered); a
motion that moves what the placement cannot observe gets a warning (also on stderr).
With --plot, also draws each joint's error over time beside the RMS per joint (needs
matplotlib: pip install 'mocapd[plot]'). Progress goes to stderr on a terminal (or with
--progress); stdout holds the table only. An existing --json or --plot file is
refused before the motion is played unless --overwrite is given; each appears whole.
Exit 0; with --max-joint-rms / --max-position-mm, exit 1 when a figure is above it."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mocapd.evaluation.rigs import FAMILIES

    parser.add_argument("--motion", metavar="BVH",
                        help="a BVH of the mocapd humanoid (default: the built-in warm-up)")
    parser.add_argument("--device", default="flock", choices=FAMILIES,
                        help="the device family to play it through (default flock)")
    parser.add_argument("--seconds", type=positive_seconds, default=10.0,
                        help="length of the built-in motion (default 10)")
    parser.add_argument("--placement", default=None,
                        help="placement profile (default: the family's own, default-12 for "
                             "12-sensor families)")
    parser.add_argument("--noise-mm", type=non_negative_float, default=0.0,
                        help="position noise, standard deviation in mm")
    parser.add_argument("--noise-deg", type=non_negative_float, default=0.0,
                        help="orientation noise, standard deviation in degrees")
    parser.add_argument("--seed", type=int, default=1, help="noise and mounting seed")
    parser.add_argument("--json", type=Path, metavar="FILE",
                        help="also write the figures as JSON")
    parser.add_argument("--plot", type=Path, metavar="FILE",
                        help="also draw the per-joint error over time and the RMS per joint "
                             "(.png, .svg or .pdf; needs matplotlib)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing --json or --plot file")
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                        help="show progress on stderr (default: only when stderr is a "
                             "terminal)")
    parser.add_argument("--max-joint-rms", type=non_negative_float, metavar="DEG",
                        help="fail (exit 1) if a sensed joint's RMS error is above this")
    parser.add_argument("--max-position-mm", type=non_negative_float, metavar="MM",
                        help="fail (exit 1) if the global position RMS error is above this")


class _MotionProgress:
    """Seconds of motion played, on stderr: redrawn in place on a terminal, else (when
    asked with --progress) a line per tenth."""

    def __init__(self, label: str, enabled: bool | None) -> None:
        self.label = label
        self.tty = sys.stderr.isatty()
        self.enabled = self.tty if enabled is None else enabled
        self.shown = -1

    def __call__(self, done_s: float, total_s: float) -> None:
        if not self.enabled or total_s <= 0:
            return
        pct = min(100, int(100 * done_s / total_s))
        text = f"{self.label}: {done_s:.1f}/{total_s:.1f} s of motion ({pct}%)"
        if self.tty:
            if pct != self.shown:
                print("\r" + text, end="", file=sys.stderr, flush=True)
        elif pct // 10 > self.shown // 10:
            print(text, file=sys.stderr, flush=True)
        self.shown = pct

    def finish(self) -> None:
        if self.enabled and self.tty:
            print("\r\033[K", end="", file=sys.stderr, flush=True)


def write_plot(report: Any, path: Path) -> Path:
    """The figure of ``report`` (an ``EvaluationReport``): its per-frame errors
    (``report.series``) and its table's RMS and largest error per joint."""
    from mocapd.plots.errors import JointRow, joint_error_figure

    series = report.series
    # Every joint the placement drives, and any other the motion moves or that is off.
    rows = [JointRow(j.name, j.rms_deg, j.max_deg, j.status) for j in report.joints
            if j.status in ("sensed", "shared") or j.moved_deg > 0 or j.max_deg > 0]
    return joint_error_figure(
        path, series.times, {r.name: series.joints[r.name] for r in rows
                             if r.name in series.joints}, rows,
        title=f"eval-mocap {report.family}: {report.frames} frames at "
              f"{report.rate_hz:.1f} Hz")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from mocapd.evaluation.ground_truth import evaluate, with_reference_start
    from mocapd.evaluation.motions import warm_up
    from mocapd.evaluation.rigs import default_placement
    from mocapd.io.bvh import BvhError, clip_to_posture_frames, read_bvh
    from mocapd.models.humanoid import build_humanoid

    for option, path in (("--json", args.json), ("--plot", args.plot)):
        problem = None if path is None else new_output_problem(path, args.overwrite)
        if problem:
            return fail(f"{option}: {problem}", 2)
    problem = None if args.plot is None else figure_problem("--plot", args.plot)
    if problem:
        return fail(problem, 2)
    skeleton = build_humanoid()
    if args.motion:
        try:
            clip = read_bvh(args.motion)
            dof, gm = clip_to_posture_frames(clip, skeleton)
        except (BvhError, OSError, ValueError) as exc:
            return fail(f"{args.motion}: {exc}", 2)
        times = clip.frame_time * np.arange(len(dof))
        times, dof, gm = with_reference_start(skeleton, times, dof, gm)
    else:
        if args.seconds <= 0:
            return fail("--seconds must be > 0", 2)
        # A rig that senses the limbs only cannot follow the trunk: keep it still there.
        times, dof, gm = warm_up(skeleton, seconds=args.seconds, still=2.0,
                                 still_trunk=args.device == "hydra")
    placement = args.placement or default_placement(args.device)
    progress = _MotionProgress(f"eval-mocap {args.device}", args.progress)
    try:
        report = evaluate(skeleton, times, dof, gm, family=args.device, placement=placement,
                          position_noise_mm=args.noise_mm,
                          orientation_noise_deg=args.noise_deg, seed=args.seed,
                          progress=progress)
    except (RuntimeError, ValueError) as exc:
        progress.finish()
        return fail(str(exc), 1)
    progress.finish()
    print(report.table())
    for warning in report.warnings:  # also in the table: stderr for scripts and logs
        print(f"eval-mocap: warning: {warning}", file=sys.stderr)
    if args.json is not None:
        try:
            write_text_whole(args.json, json.dumps(report.to_dict(), indent=2))
        except OSError as exc:
            return fail(f"cannot write {args.json}: {exc.strerror or exc}", 1)
    if args.plot is not None:
        try:
            with replaced_whole(args.plot) as part:
                write_plot(report, part)
        except OSError as exc:
            return fail(f"cannot write {args.plot}: {exc.strerror or exc}", 1)
    failed = []
    if args.max_joint_rms is not None and report.worst_sensed_rms_deg() > args.max_joint_rms:
        failed.append(f"sensed joint RMS {report.worst_sensed_rms_deg():.3f} deg > "
                      f"{args.max_joint_rms}")
    if (args.max_position_mm is not None and report.position_rms_mm is not None
            and report.position_rms_mm > args.max_position_mm):
        failed.append(f"position RMS {report.position_rms_mm:.3f} mm > {args.max_position_mm}")
    if failed:
        print("eval-mocap: " + "; ".join(failed), file=sys.stderr)
        return 1
    return 0
