"""``mocapd run``: the daemon in the foreground, from a config file, until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from mocapd.cli._common import fail

COMMAND = "run"
HELP = "run the daemon: devices -> agents -> postures over ZeroMQ, until Ctrl-C"
DESCRIPTION = """\
Load the configuration (docs/configuration.md), check all of it before anything starts
(errors name the file, line and key), bind the control and publish sockets, start the
devices and serve until SIGINT or SIGTERM. On stop every device is put to rest the way
its manual says (the driver's shutdown) and recordings are flushed and closed.

exit codes: 0 stopped cleanly, 1 the daemon could not start (a port in use, a key
file), 2 bad usage or a bad configuration."""

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--config", "-c", required=True, type=Path, metavar="FILE",
                        help="the rig's TOML configuration")
    parser.add_argument("--control", metavar="EP", default=None,
                        help="control endpoint, overrides [daemon] control")
    parser.add_argument("--publish", metavar="EP", default=None,
                        help="publish endpoint, overrides [daemon] publish")
    parser.add_argument("--check", action="store_true",
                        help="validate the configuration and exit")
    parser.add_argument("-v", "--verbose", action="count", default=0, dest="run_verbose",
                        help="more log output (-vv for debug)")


def run(args: argparse.Namespace) -> int:
    from mocapd.daemon.config import endpoint_problem, load_config
    from mocapd.tomlsource import TomlError

    if args.run_verbose:
        level = logging.WARNING - 10 * min(args.run_verbose, 2)
        logging.getLogger().setLevel(min(logging.getLogger().level, level))
    try:
        config = load_config(args.config)
    except TomlError as exc:
        return fail(_placement_hint(args.config) or str(exc), 2)
    daemon = config.daemon
    overrides = {k: v for k, v in (("control", args.control), ("publish", args.publish)) if v}
    for option, endpoint in overrides.items():
        problem = endpoint_problem(endpoint, daemon.curve_keys)
        if problem:
            return fail(f"--{option}: {problem}", 2)
    config.daemon = replace(daemon, **overrides)
    control, publish = config.daemon.control, config.daemon.publish
    if control == publish and not control.endswith((":*", ":0")):
        return fail("the control and publish endpoints must differ", 2)
    from mocapd.cli.simulated import start_simulated

    try:
        simulated = start_simulated(config)
    except TomlError as exc:
        return fail(str(exc), 2)
    except OSError as exc:
        return fail(f"a simulated device's simulator could not start: {exc}", 1)
    with simulated:
        for entry in simulated.started:
            for warning in entry.warnings:
                print(f"mocapd: simulated device {entry.device}: {warning}", file=sys.stderr,
                      flush=True)
        if args.check:
            sims = (f"; {len(simulated.started)} simulated, their simulators started and "
                    "stopped" if simulated.started else "")
            print(f"{args.config}: OK ({len(config.devices)} devices, "
                  f"{len(config.agents)} agents{sims})")
            return 0
        for entry in simulated.started:
            print(f"mocapd: device {entry.device} on a simulated {entry.model} "
                  f"({entry.connection})", file=sys.stderr, flush=True)
        return _serve(config)


def _placement_hint(path: Path) -> str | None:
    """What to say when ``path`` is a sensor placement file rather than a daemon config
    (examples/ keeps both side by side), or None."""
    import tomllib

    try:
        table = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, RecursionError, tomllib.TOMLDecodeError):
        return None
    if "sensor" not in table or "devices" in table or "agents" in table:
        return None
    return (f"{path} is a sensor placement ([[sensor]] tables binding sensors to "
            "segments), not a daemon config: a live-mocap action names it "
            "(params.placement), mocapd sim --placement and mocapd eval-mocap --placement "
            "take it")


def _serve(config: Any) -> int:
    from mocapd.animation.action import ActionError
    from mocapd.daemon.service import Service, ServiceError

    try:
        service = Service.from_config(config)
    except (ValueError, OSError, ActionError) as exc:
        return fail(f"cannot build the rig: {exc}", 1)

    def ready(started: Service) -> None:
        ep = started.endpoints
        print(f"mocapd: serving {len(config.devices)} devices, {len(config.agents)} agents; "
              f"control {ep['control']}, publish {ep['publish']}", file=sys.stderr, flush=True)

    try:
        return service.run(on_ready=ready)
    except ServiceError as exc:
        return fail(str(exc), 1)
