"""``mocapd convert``: a daemon's posture recording -> a BVH file."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from mocapd.cli._common import (
    fail,
    new_output_problem,
    positive_float,
    recording_missing,
    recording_path,
    target_rig,
    write_text_whole,
)

COMMAND = "convert"
HELP = "convert a daemon's posture recording (ctl record start --agent) to BVH or glTF"
DESCRIPTION = """\
Read a posture recording the daemon wrote (mocapd ctl record start --agent A NAME: the
file in its recordings directory) and write it as a BVH file of the agent's skeleton,
as mocapd record-bvh would have written it live: postures lost on the way repeated to
keep the time line (a restart of the publisher is counted, not filled), the frame rate
from the postures' stamps unless --rate. The BVH appears whole or not at all; an
existing one (or --summary-json) is replaced only with --overwrite. A summary goes to stderr.

--gltf OUT.glb (with or instead of --bvh) writes a skinned glTF 2.0 binary of the same
postures, each at its sequence number times the frame time: lost postures are bridged
by the file's LINEAR samplers instead of repeated (docs/gltf.md).

exit codes: 0 converted, 1 the recording holds no posture, 2 bad usage or a file that is
not a posture recording."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("recording", type=Path, metavar="REC",
                        help="posture recording written by the daemon: a path, or the NAME of ctl "
                             "record start (in the default recordings directory)")
    parser.add_argument("--bvh", type=Path, default=None, metavar="OUT.bvh",
                        help="BVH file to write")
    parser.add_argument("--gltf", type=Path, default=None, metavar="OUT.glb",
                        help="skinned glTF 2.0 binary to write (docs/gltf.md); with or "
                             "instead of --bvh")
    parser.add_argument("--rate", type=positive_float, default=None, metavar="HZ",
                        help="frame rate of the BVH (default: the recorded posture rate)")
    parser.add_argument("--target", default=None, metavar="RIG",
                        help="write the BVH on this rig (mixamo, unity, unreal, cmu or a rig "
                             "map .toml; docs/outputs.md), as record-bvh --target")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing --bvh, --gltf or --summary-json")
    parser.add_argument("--summary-json", type=Path, default=None, metavar="PATH",
                        help="also write the summary as a JSON object (the BVH's, else the glTF's)")


def run(args: argparse.Namespace) -> int:
    from mocapd.apps.replay import PostureRecordingFile, RecordingError, recording_to_bvh

    if args.bvh is None and args.gltf is None:
        return fail("give --bvh OUT.bvh, --gltf OUT.glb or both", 2)
    for out in (args.bvh, args.gltf, args.summary_json):
        problem = None if out is None else new_output_problem(out, args.overwrite)
        if problem:
            return fail(problem, 2)
    if args.gltf is not None and args.target is not None:
        return fail("--target applies to --bvh only", 2)
    target, problem = target_rig(args.target)
    if problem:
        return fail(problem, 2)
    args.recording = recording_path(args.recording)
    missing = recording_missing(args.recording)
    if missing:
        return fail(missing, 2)
    try:
        recording = PostureRecordingFile.open(args.recording)
    except RecordingError as exc:
        return fail(str(exc), 2)
    if args.gltf is not None:
        code = _gltf(recording, args)
        if code or args.bvh is None:
            return code
    try:
        summary = recording_to_bvh(recording, args.bvh, rate=args.rate,
                                   overwrite=args.overwrite, target=target)
    except FileExistsError:
        return fail(f"{args.bvh} exists (use --overwrite)", 2)
    except RecordingError as exc:
        return fail(str(exc), 1)
    except ValueError as exc:
        return fail(f"cannot write {recording.agent} as BVH: {exc}", 1)
    except OSError as exc:
        return fail(f"cannot write {args.bvh}: {exc.strerror or exc}", 2)
    rate = f"{1.0 / summary.frame_time:.2f} Hz" if summary.frame_time else "unknown rate"
    notes = [f"{summary.gaps} lost ({summary.filled} filled)"] if summary.gaps else []
    if summary.restarts:
        notes.append(f"{summary.restarts} publisher restarts")
    if recording.damaged:
        notes.append(f"{recording.damaged} damaged postures passed over")
    if recording.cut:
        notes.append("the recording ends cut short")
    print(f"mocapd convert: {summary.frames} frames of {recording.agent} to {args.bvh} "
          f"({rate}, from {summary.rate_source}){'; ' + ', '.join(notes) if notes else ''}",
          file=sys.stderr)
    if args.summary_json:
        facts = {**summary.to_dict(), "damaged": recording.damaged, "cut": recording.cut,
                 "recording": str(args.recording)}
        write_text_whole(args.summary_json, json.dumps(facts, indent=2) + "\n")
    return 0


def _gltf(recording: Any, args: argparse.Namespace) -> int:
    """Write ``--gltf``: the recording's postures at their sequence times (docs/gltf.md)."""
    from mocapd.io.gltf import frames_from_postures, write_gltf
    from mocapd.io.posture_recording import skeleton_from_message

    message = recording.skeleton
    try:
        skeleton = skeleton_from_message(message)
        times, dof, gm, counts = frames_from_postures(
            recording.postures(), message.skeleton_version, message.n_dof, rate=args.rate)
        if not len(times):
            return fail(f"{recording.path}: no posture of {recording.agent} to convert", 1)
        summary = write_gltf(args.gltf, skeleton, dof, gm, times, name=recording.agent,
                             overwrite=args.overwrite)
    except FileExistsError:
        return fail(f"{args.gltf} exists (use --overwrite)", 2)
    except ValueError as exc:
        return fail(f"cannot write {recording.agent} as glTF: {exc}", 1)
    except OSError as exc:
        return fail(f"cannot write {args.gltf}: {exc.strerror or exc}", 2)
    notes = [f"{counts['gaps']} lost (bridged)"] if counts["gaps"] else []
    if counts["restarts"]:
        notes.append(f"{counts['restarts']} publisher restarts")
    if counts["skipped_other_skeleton"]:
        notes.append(f"{counts['skipped_other_skeleton']} postures of another skeleton skipped")
    if recording.damaged:
        notes.append(f"{recording.damaged} damaged postures passed over")
    print(f"mocapd convert: {summary.frames} frames of {recording.agent} to {args.gltf} "
          f"({summary.bones} bones, {summary.duration:.3f} s)"
          f"{'; ' + ', '.join(notes) if notes else ''}", file=sys.stderr)
    if args.summary_json and args.bvh is None:  # with --bvh the BVH's summary is written
        facts = {"path": str(summary.path), "agent": recording.agent, "frames": summary.frames,
                 "bones": summary.bones, "duration": summary.duration, **counts,
                 "damaged": recording.damaged, "cut": recording.cut,
                 "recording": str(args.recording)}
        write_text_whole(args.summary_json, json.dumps(facts, indent=2) + "\n")
    return 0
