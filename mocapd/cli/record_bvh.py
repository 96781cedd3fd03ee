"""``mocapd record-bvh``: record an agent's published postures to a BVH file."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from pathlib import Path

from mocapd.cli._common import (
    endpoint,
    fail,
    new_output_problem,
    non_negative_int,
    positive_float,
    positive_seconds,
    target_rig,
    write_text_whole,
)
from mocapd.partial_names import free_partial_name

COMMAND = "record-bvh"
HELP = "record an agent's published postures to BVH (skeleton from the skeleton message)"
DESCRIPTION = """\
Subscribe (keep-all) to a daemon's posture.AGENT and skeleton.AGENT topics and write a
BVH file: the hierarchy from the first skeleton message (the daemon sends it to a new
subscriber), one frame per posture of that skeleton version. The frame time is 1/--rate,
else the rate observed from the postures' time stamps over their sequence numbers.
Lost postures (sequence gaps) are counted and filled by holding the last posture (up to
--max-fill frames) so the file keeps the stream's time line. The file is valid on disk
after every flush (once a second); Ctrl-C, SIGTERM or --seconds finish it cleanly.

An existing OUT.bvh is refused unless --overwrite; with it the recording goes live to a
partial BVH beside it (take.bvh -> take.partial.bvh, valid after every flush too), moved
over OUT.bvh when the recording ends with frames written: no daemon, no such agent, a
crash or a kill leaves the old file as it was (after a crash or kill the partial BVH
holds what was recorded).

  mocapd record-bvh --agent alice --seconds 10 take1.bvh
  mocapd record-bvh --agent alice --target mixamo take1-mixamo.bvh

--target writes the hierarchy of another rig (a shipped rig map: mixamo, unity, unreal,
cmu; or a rig map .toml file; docs/outputs.md) with the motion retargeted onto it.

exit codes: 0 frames were written, 1 no skeleton arrived within --wait (no file), no
posture arrived (a file with the hierarchy and no frame) or the skeleton cannot be
written as BVH, 2 bad usage or a file that cannot be written."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("out", type=Path, metavar="OUT.bvh", help="BVH file to write")
    parser.add_argument("--agent", required=True, help="the agent whose postures to record")
    parser.add_argument("--endpoint", type=endpoint, default="tcp://127.0.0.1:7701", metavar="EP",
                        help="the daemon's data endpoint (default %(default)s)")
    parser.add_argument("--control", type=endpoint, default=None, metavar="EP",
                        help="also ask this control endpoint for the skeleton "
                             "(default: wait for the skeleton message)")
    parser.add_argument("--seconds", type=positive_seconds, default=None,
                        help="stop after this many seconds from the first posture "
                             "(default: until Ctrl-C)")
    parser.add_argument("--rate", type=positive_float, default=None,
                        help="frames per second of the file (default: observed)")
    parser.add_argument("--max-fill", type=non_negative_int, default=240,
                        help="longest gap in frames filled by holding the last posture")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing file when the recording ends with frames "
                             "(recorded into OUT.partial.bvh until then), and --summary-json")
    parser.add_argument("--wait", type=positive_float, default=10.0,
                        help="give up if no skeleton arrived after this many seconds "
                             "(default 10)")
    parser.add_argument("--summary-json", type=Path, default=None, metavar="PATH",
                        help="also write the summary as a JSON object")
    parser.add_argument("--target", default=None, metavar="RIG",
                        help="write the motion on this rig (mixamo, unity, unreal, cmu or a "
                             "rig map .toml; default: the skeleton's own hierarchy)")
    parser.add_argument("--curve", default=None, metavar="DIR",
                        help="CURVE key folder (mocapd keys) for a daemon off loopback")


def partial_bvh_path(path: Path) -> Path:
    """A free name beside ``path`` to record into until the recording replaces it
    (``take.bvh`` -> ``take.partial.bvh``; :mod:`mocapd.partial_names`)."""
    return free_partial_name(path, path.suffix, os.path.lexists)


def run(args: argparse.Namespace) -> int:
    import zmq

    from mocapd.cli.watch import sigterm_as_ctrl_c
    from mocapd.io.posture_recording import PostureRecorder
    from mocapd.protocol import ControlClient, ProtocolError, Subscriber
    from mocapd.protocol.topics import is_valid_name

    if not is_valid_name(args.agent):
        return fail(f"--agent {args.agent!r} is not a valid agent name", 2)
    for out in (args.out, args.summary_json):
        problem = None if out is None else new_output_problem(out, args.overwrite)
        if problem:
            return fail(problem, 2)
    if args.rate is not None and not args.rate > 0:
        return fail("--rate must be positive", 2)
    target, problem = target_rig(args.target)
    if problem:
        return fail(problem, 2)
    # An existing file is replaced only by a recording that ends with frames: until then
    # it goes to a partial BVH beside it (the file linked to, for a symlink).
    replaces = args.out if args.overwrite and os.path.isfile(args.out) else None
    path = args.out if replaces is None else partial_bvh_path(Path(os.path.realpath(args.out)))
    kept = "" if replaces is None else f" ({args.out} kept as it was)"

    def discard_partial() -> None:
        if replaces is not None:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()

    recorder = PostureRecorder(path, args.agent, rate=args.rate, max_fill=args.max_fill,
                               target=target)
    control = None
    try:
        if args.control:
            control = ControlClient(args.control, curve=args.curve)
        sub = Subscriber.recorder(args.endpoint, agents=[args.agent], control=control,
                                  curve=args.curve)
    except (ValueError, ProtocolError, OSError, zmq.ZMQError) as exc:
        if control is not None:
            control.close()
        return fail(f"cannot subscribe to {args.endpoint}: {exc}", 2)
    if replaces is not None:
        print(f"mocapd record-bvh: recording to {path}; it replaces {args.out} when the "
              f"recording ends with frames in it (until then {args.out} stays as it was: a "
              f"crash or kill leaves both, {path} holding what was recorded)", file=sys.stderr)
    t0 = time.monotonic()
    first_posture: float | None = None
    interrupted = False
    error = None
    try:
        with sigterm_as_ctrl_c(), sub:
            while True:
                now = time.monotonic()
                if first_posture is None and recorder.frames:
                    first_posture = now
                if args.seconds is not None and first_posture is not None \
                        and now - first_posture >= args.seconds:
                    break
                if recorder.writer is None and now - t0 >= args.wait:
                    error = f"no skeleton of {args.agent} within {args.wait:g} s"
                    break
                message = sub.recv(timeout=0.25)
                if message is not None:
                    recorder.feed(message)
    except KeyboardInterrupt:
        interrupted = True
    except ValueError as exc:  # SkeletonError, BvhError: the skeleton cannot be recorded
        discard_partial()  # nothing was written to it
        return fail(f"cannot record {args.agent} as BVH: {exc}{kept}", 1)
    except OSError as exc:
        return fail(f"cannot write {path}: {exc}{_left(replaces, path)}", 2)
    finally:
        if control is not None:
            control.close()
    try:
        summary = recorder.close()
    except OSError as exc:
        return fail(f"cannot write {path}: {exc}{_left(replaces, path)}", 2)
    if replaces is not None:
        summary.path = args.out
        if summary.frames:
            try:
                os.replace(path, os.path.realpath(args.out))
            except OSError as exc:
                return fail(f"cannot move {path} over {args.out}: {exc.strerror or exc} "
                            f"(the recording is in {path})", 1)
            kept = ""
        else:
            discard_partial()
    frame_time = "-" if summary.frame_time is None else f"{summary.frame_time * 1000:.3f} ms"
    where = f"recorded{kept}" if kept else f"to {args.out}"
    print(f"mocapd record-bvh: {summary.frames} frames of {args.agent} {where} "
          f"(frame time {frame_time} from {summary.rate_source}; {summary.received} postures "
          f"received, {summary.gaps} lost, {summary.filled} filled, {summary.restarts} "
          f"restarts, {summary.skipped_before_skeleton} before the skeleton, "
          f"{summary.skipped_other_skeleton} of another skeleton version)"
          f"{' - interrupted' if interrupted else ''}", file=sys.stderr)
    if args.summary_json is not None:
        try:
            write_text_whole(args.summary_json, json.dumps(summary.to_dict(), indent=2) + "\n")
        except OSError as exc:
            return fail(f"cannot write {args.summary_json}: {exc.strerror or exc}", 2)
    if error is not None:
        return fail(f"{error}{kept}", 1)
    if not summary.frames:
        return fail(f"no posture of {args.agent} was recorded{kept}", 1)
    return 0


def _left(replaces: Path | None, path: Path) -> str:
    """What a failed write leaves, for its error: the old file, and the partial BVH with
    what was flushed to it before."""
    if replaces is None:
        return ""
    partial = f"; {path} holds what was recorded" if path.exists() else ""
    return f" ({replaces} kept as it was{partial})"
