"""``mocapd replay``: a daemon's posture recording published again as a live stream."""

from __future__ import annotations

import argparse
import sys
import threading
from pathlib import Path

from mocapd.cli._common import (
    endpoint,
    fail,
    positive_or_inf,
    positive_seconds,
    recording_missing,
    recording_path,
)

COMMAND = "replay"
HELP = "publish a daemon's posture recording as a live stream (for watch, clients, viewers)"
DESCRIPTION = """\
Publish a posture recording the daemon wrote (mocapd ctl record start --agent A NAME) on
the daemon's protocol, as the daemon would: the agent's skeleton to each new subscriber,
its postures at the recorded pace (--speed times faster; inf: as fast as they go), a
status message every second. Sequence numbers go on across --loop laps and the stamps
are moved to this host's clock, so mocapd watch, mocapd record-bvh and the clients see a
daemon with one agent. Binds --publish like a daemon (loopback unless CURVE keys: use
mocapd relay to serve other hosts); a daemon already publishing there is an error.
Stops at the recording's end (without --loop), after --seconds, on Ctrl-C or SIGTERM.

exit codes: 0 published, 1 the endpoint is in use or nothing was published, 2 bad
usage or a file that is not a posture recording."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("recording", type=Path, metavar="REC",
                        help="posture recording written by the daemon: a path, or the NAME of ctl "
                             "record start (in the default recordings directory)")
    parser.add_argument("--publish", type=endpoint, default="tcp://127.0.0.1:7701",
                        metavar="EP", help="where to publish (default %(default)s)")
    parser.add_argument("--agent", default=None, metavar="NAME",
                        help="publish under this agent name (default: the recorded one)")
    parser.add_argument("--loop", action="store_true",
                        help="start over at the end (default: stop)")
    parser.add_argument("--speed", type=positive_or_inf, default=1.0,
                        help="pace multiplier; inf: as fast as possible (default 1)")
    parser.add_argument("--seconds", type=positive_seconds, default=None,
                        help="stop after this many seconds")


def run(args: argparse.Namespace) -> int:
    import zmq

    from mocapd.apps.replay import PostureRecordingFile, RecordingError, RecordingReplay
    from mocapd.cli.watch import sigterm_as_ctrl_c
    from mocapd.daemon.config import endpoint_problem
    from mocapd.protocol.schema import ProtocolError, validate_name

    problem = endpoint_problem(args.publish, None)
    if problem:
        return fail(f"--publish: {problem}", 2)
    if args.agent is not None:
        try:
            validate_name(args.agent, "agent")
        except ProtocolError:
            return fail(f"--agent {args.agent!r} is not a valid agent name", 2)
    args.recording = recording_path(args.recording)
    missing = recording_missing(args.recording)
    if missing:
        return fail(missing, 2)
    try:
        recording = PostureRecordingFile.open(args.recording)
    except RecordingError as exc:
        return fail(str(exc), 2)
    replay = RecordingReplay(recording, args.publish, speed=args.speed, loop=args.loop,
                             agent=args.agent)
    try:
        replay.start()
    except zmq.ZMQError as exc:
        return fail(f"cannot publish on {args.publish}: {exc} (a daemon already there?)", 1)
    print(f"mocapd replay: {recording.agent} from {args.recording} on {args.publish}"
          f"{' (looping)' if args.loop else ''}; try: mocapd watch --endpoint "
          f"{args.publish}", file=sys.stderr, flush=True)
    stop = threading.Event()
    interrupted = False
    try:
        with sigterm_as_ctrl_c():
            try:
                summary = replay.run(stop, args.seconds)
            except KeyboardInterrupt:
                interrupted = True
                summary = replay.summary
    finally:
        replay.close()
    notes = f", {summary.damaged} damaged passed over" if summary.damaged else ""
    print(f"mocapd replay: {summary.postures} postures of {replay.agent} in "
          f"{summary.laps} laps{notes}{' - interrupted' if interrupted else ''}",
          file=sys.stderr)
    if not summary.postures:
        return fail(f"{args.recording}: no posture published", 1)
    return 0
