"""``mocapd demo``: the whole live path on a simulated tracker, no hardware and no files."""

from __future__ import annotations

import argparse
import contextlib
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from mocapd.cli._common import fail, folder_problem, positive_seconds

COMMAND = "demo"
HELP = "live mocap end to end on a simulated 12-sensor tracker (no hardware needed)"
DESCRIPTION = """\
Start a simulated 12-sensor tracker (by default a Flock of Birds with 12 birds on one
pseudo-terminal; --device picks another family) worn by a virtual performer doing a
warm-up (it starts standing still in the reference posture), and the daemon with the
real driver on it. The demo calibrates through the control socket,
runs live mocap with breathing added on top, and midway starts the keyframe clip --clip
on the arms with a higher priority (the clip takes the arms over with a transition; the
live mocap keeps the rest of the body, and regains the arms when the clip stops).

With --capture (or when a capture of the family is bundled in mocapd/data/captures)
the device is that capture replayed on a pty at its recorded pace instead of the
performer, until its end; --save-capture FILE records a performer run for that (an
existing FILE is replaced only with --overwrite, when the demo ends with device frames
recorded: until then the run is recorded to FILE's partial capture beside it,
take.partial.mcr.gz, which a crash or kill leaves with what was recorded).

Postures are published on the default endpoints (tcp://127.0.0.1:7701, control on
tcp://127.0.0.1:7700), or on free loopback ports if those are taken (the first lines say
which): 'mocapd watch --endpoint EP' or any Subscriber can look at them meanwhile.
With --view the demo also serves the 3D web viewer ('mocapd view') and prints its URL:
open it in a browser to see the performer move.

A live line each second: device frames/s and state, postures/s, the age of the postures
as a subscriber sees them (median/p99), sequence gaps, faults, action weights.
Ctrl-C (or --seconds) stops it and prints a summary.

exit codes: 0 postures were published and received, 1 the device never streamed or no
posture arrived, 2 bad usage (also: no such capture or clip, --save-capture file exists
without --overwrite)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--seconds", type=positive_seconds, default=None,
                        help="stop after this many seconds of live mocap (default: Ctrl-C); "
                             "the keyframe then starts at the middle")
    parser.add_argument("--device", default="flock",
                        choices=("flock", "fastrak", "liberty", "xsens-can"),
                        help="simulated 12-sensor rig: flock (12 birds on one port, the "
                             "default), fastrak (three units of 4), liberty (12 stations), "
                             "xsens-can (12 MTi on SLCAN, orientation only)")
    parser.add_argument("--no-keyframe", action="store_true",
                        help="do not start the keyframe clip on the arms")
    parser.add_argument("--clip", default="wave",
                        help="keyframe clip: a shipped clip name or a BVH file of the humanoid "
                             "(default %(default)s)")
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--capture", default=None, metavar="FILE|NAME",
                        help="replay this serial capture (a file, or a capture bundled in "
                             "mocapd/data/captures) instead of the virtual performer; "
                             "default: a bundled capture of --device if there is one")
    source.add_argument("--performer", action="store_true",
                        help="use the virtual performer even if a capture is bundled")
    parser.add_argument("--save-capture", type=Path, default=None, metavar="FILE",
                        help="record the simulated device's raw traffic (both directions) "
                             "to this capture (.mcr, .mcr.gz), to replay it with --capture")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing --save-capture when the demo ends")
    parser.add_argument("--publish", default="tcp://127.0.0.1:7701", metavar="EP",
                        help="data endpoint to bind (default %(default)s; a free port if taken)")
    parser.add_argument("--control", default="tcp://127.0.0.1:7700", metavar="EP",
                        help="control endpoint to bind (default %(default)s; a free port if "
                             "taken)")
    parser.add_argument("--view", nargs="?", const="127.0.0.1:8080", default=None,
                        metavar="HOST:PORT",
                        help="also serve the 3D web viewer (mocapd view) of the stream, by "
                             "default on 127.0.0.1:8080 (a free port if taken); the URL is "
                             "printed before the status lines")


def _weights(actions: list[dict[str, Any]]) -> str:
    return " ".join(f"{a['name']} {a['weight']:.2f}" for a in actions) or "-"


def live_line(report: dict[str, Any], agent: str) -> str:
    """One line of rates and latency from a :class:`~mocapd.cli.watch.WatchStats` report."""
    parts: list[str] = []
    faults = 0
    for name, d in report["devices"].items():
        parts.append(f"{name} {d['rate_hz']:.0f} frames/s {d['state']}")
        faults += sum(d["faults"].values())
    a = report["agents"].get(agent)
    if a is None:
        parts.append("no posture yet")
    else:
        age = a["latency_ms"]["age"]
        age_text = "-" if age is None else f"{age['median']:.2f}/{age['p99']:.2f} ms"
        parts.append(f"postures {a['rate_hz']:.0f}/s")
        parts.append(f"age median/p99 {age_text}")
        parts.append(f"gaps {a['gaps_total']}")
    parts.append(f"faults {faults}")
    if a is not None:
        parts.append(_weights(a["actions"]))
    return f"[{report['t']:6.1f} s] " + " | ".join(parts)


def run(args: argparse.Namespace) -> int:
    from mocapd.cli.watch import sigterm_as_ctrl_c

    with sigterm_as_ctrl_c():  # SIGTERM ends the demo as Ctrl-C does, cleanly
        return _run(args)


def fault_text(faults: dict[str, int]) -> str:
    """Counted faults as the device lines give them (``implausible=12, lost_sync=1``)."""
    return ", ".join(f"{kind}={n}" for kind, n in sorted(faults.items()) if n) or "none"


def _run(args: argparse.Namespace) -> int:
    import zmq

    from mocapd.apps.demo import DEMO_AGENT, Demo, DemoOptions, resolve_capture
    from mocapd.cli.watch import WatchStats
    from mocapd.daemon.service import ServiceError
    from mocapd.protocol import Subscriber

    if args.seconds is not None and not args.seconds > 0:
        return fail("--seconds must be positive", 2)
    if args.capture:
        try:
            resolve_capture(args.capture)
        except ValueError as exc:
            return fail(str(exc), 2)
    if not args.no_keyframe:
        from mocapd.actions.keyframe import resolve_clip

        try:
            resolve_clip(args.clip)
        except ValueError as exc:
            return fail(str(exc), 2)
    from mocapd.daemon.config import endpoint_problem

    for option, endpoint in (("--control", args.control), ("--publish", args.publish)):
        problem = endpoint_problem(endpoint, None)
        if problem and "CURVE" in problem:  # the demo binds plain sockets
            problem = f"the demo binds loopback endpoints only (tcp://127.0.0.1:PORT); got " \
                      f"{endpoint}"
        if problem:
            return fail(f"{option}: {problem}", 2)
    save_to = args.save_capture
    if args.save_capture is not None:
        if args.capture:
            return fail("--save-capture records the performer; it excludes --capture", 2)
        if args.save_capture.exists():
            if not args.overwrite:
                return fail(f"--save-capture: {args.save_capture} exists (use --overwrite)", 2)
            if not args.save_capture.is_file():
                return fail(f"--save-capture: {args.save_capture} is not a file", 2)
            # The daemon's device recording makes a new file: it records the run to a
            # partial capture, moved over the old one when the demo has ended.
            from mocapd.drivers.capture.recorder import partial_path

            save_to = partial_path(os.path.realpath(args.save_capture), "serial")
        problem = folder_problem(args.save_capture)
        if problem:
            return fail(f"--save-capture: {problem}", 2)
    replaces = args.save_capture if save_to != args.save_capture else None
    options = DemoOptions(device=args.device, keyframe=not args.no_keyframe, clip=args.clip,
                          control=args.control, publish=args.publish,
                          capture="" if args.performer or args.save_capture else args.capture,
                          save_capture=save_to)
    if args.seconds is not None:  # one takeover, at the middle, until the end
        options.keyframe_at = args.seconds / 2.0
        options.keyframe_for = None
    view_address = None
    if args.view is not None:
        from mocapd.loopback import parse_http

        try:
            view_address = parse_http(args.view)
        except ValueError as exc:
            return fail(str(exc).replace("--http", "--view"), 2)
    print("mocapd demo: starting the simulated tracker and the daemon...", flush=True)
    if replaces is not None:
        print(f"mocapd demo: recording to {save_to}; it replaces {replaces} when the demo "
              f"ends with device frames recorded (until then {replaces} stays as it was: a "
              f"crash or kill leaves both, {save_to} holding what was recorded)", flush=True)
    demo = Demo(options)
    try:
        demo.start()
    except (RuntimeError, ServiceError, ValueError, OSError, zmq.ZMQError) as exc:
        _end_capture(save_to, replaces, keep=False)
        return fail(f"the demo could not start: {exc}", 1)
    except KeyboardInterrupt:
        _end_capture(save_to, replaces, keep=False)
        return 130
    viewer = None
    if view_address is not None:
        try:
            viewer = _start_viewer(demo.endpoints["publish"], *view_address)
        except OSError as exc:
            demo.stop()
            _end_capture(save_to, replaces, keep=False)
            return fail(f"the viewer could not start on {args.view}: {exc.strerror or exc}", 1)
    ages: list[float] = []
    stats = WatchStats()
    device_stats: list[Any] = []
    try:
        endpoints = demo.endpoints
        ports = " (requested endpoints taken: free ports)" if demo.used_free_ports else ""
        links = ", ".join(f"{d.name} on {d.link.get('port') or d.link.get('channel')}"
                          for d in demo.rig.devices)
        print(f"mocapd demo: {links}; publishing on {endpoints['publish']}, control on "
              f"{endpoints['control']}{ports}", flush=True)
        print(f"mocapd demo: agent {DEMO_AGENT}; try: mocapd watch --endpoint "
              f"{endpoints['publish']}", flush=True)
        if viewer is not None:
            taken = "" if viewer.port == view_address[1] or not view_address[1] else \
                f" (port {view_address[1]} taken: a free one)"
            print(f"mocapd demo: 3D viewer on {viewer.url}{taken}: open it in a browser",
                  flush=True)
        for event in demo.events:
            print(f"mocapd demo: [{event.t:6.1f} s] {event.what}", flush=True)
        with Subscriber(endpoints["publish"], agents=[DEMO_AGENT],
                        topics=("posture", "skeleton", "status")) as sub:
            stats = WatchStats()
            t0 = time.monotonic()
            deadline = None if args.seconds is None else t0 + args.seconds
            next_line = t0 + 1.0
            try:
                ended = False
                tail_frames = -1
                while deadline is None or time.monotonic() < deadline:
                    if demo.finished and not ended:
                        ended = True
                        print("mocapd demo: the capture has been replayed to its end",
                              flush=True)
                    if ended:
                        # The last frames still travel (a loaded machine reads the port
                        # late): go on until the devices had none for 0.5 s.
                        frames = sum(demo.service.device(name).stats().frames
                                     for name in demo.service.devices)
                        if frames != tail_frames:
                            tail_frames = frames
                            deadline = time.monotonic() + 0.5
                    message = sub.recv(timeout=0.1)
                    if message is not None:
                        stats.add(message)
                        if message.kind == "posture" and message.age_ns is not None \
                                and len(ages) < 1_000_000:
                            ages.append(message.age_ns / 1e6)
                    for event in demo.step():
                        print(f"mocapd demo: [{event.t:6.1f} s] {event.what}", flush=True)
                    now = time.monotonic()
                    if now >= next_line:
                        next_line += 1.0
                        print(live_line(stats.report(now), DEMO_AGENT), flush=True)
            except KeyboardInterrupt:
                pass
            device_stats = [demo.service.device(name).stats() for name in demo.service.devices]
    finally:
        if viewer is not None:
            viewer.stop()
        demo.stop()
    received = stats.totals[DEMO_AGENT]
    elapsed = time.monotonic() - stats.started
    if ages:
        median, p99 = np.percentile(np.asarray(ages), [50.0, 99.0])
        age_text = f"age median {median:.2f} ms, p99 {p99:.2f} ms"
    else:
        age_text = "no age measured"
    device_frames = sum(d.frames for d in device_stats)
    try:
        _end_capture(save_to, replaces, keep=device_frames > 0)
    except OSError as exc:
        return fail(f"cannot move {save_to} over {replaces}: {exc.strerror or exc} (the "
                    f"recording is in {save_to})", 1)
    if replaces is not None:
        print(f"mocapd demo: {'capture saved to' if device_frames else 'nothing recorded, kept'}"
              f" {replaces}", flush=True)
    faults: dict[str, int] = {}
    for d in device_stats:
        for kind, n in d.faults.items():
            faults[kind] = faults.get(kind, 0) + n
    print(f"mocapd demo: {elapsed:.1f} s, {received} postures ({received / elapsed:.1f}/s), "
          f"{device_frames} device frames, {age_text}, gaps {stats.gaps_total[DEMO_AGENT]}, "
          f"faults {fault_text(faults)}", flush=True)
    if not received:
        return fail("no posture was received", 1)
    if demo.calibrated_at is None and elapsed > 10.0:
        # Long enough for a calibration: postures without live mocap are not the demo.
        return fail("live mocap never ran: the calibration did not complete", 1)
    return 0


def _end_capture(partial: Path | None, replaces: Path | None, keep: bool) -> None:
    """When the run was recorded to ``partial`` for ``replaces`` (``--overwrite``): move
    it over ``replaces`` (``keep``: the devices gave frames) or remove it."""
    if partial is None or replaces is None:
        return
    if keep:
        os.replace(partial, os.path.realpath(replaces))
    else:
        with contextlib.suppress(FileNotFoundError):
            partial.unlink()


def _start_viewer(endpoint: str, host: str, port: int) -> Any:
    """The viewer's server on ``host:port`` (a free port when that one is taken), started."""
    import errno

    from mocapd.viewer.server import ViewerServer

    try:
        return ViewerServer(endpoint, host, port).start()
    except OSError as exc:
        if exc.errno != errno.EADDRINUSE or port == 0:
            raise
    return ViewerServer(endpoint, host, 0).start()
