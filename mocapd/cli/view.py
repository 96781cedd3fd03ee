"""``mocapd view``: the daemon's agents live in 3D in a web browser."""

from __future__ import annotations

import argparse
import asyncio
import sys

from mocapd.cli._common import fail
from mocapd.loopback import parse_http

COMMAND = "view"
HELP = "a web page showing the daemon's agents live in 3D (HTTP + WebSocket bridge)"
DESCRIPTION = """\
Serve a web page that shows the daemon's agents live in 3D: the skeletons with their
display shapes, moved by the postures; an orbit camera (drag, wheel); a side panel with
the devices (state, rate, faults), each agent's actions and their live weights, the
latency of each stage and, when the daemon publishes them, the sensor readings.

The server subscribes to the daemon's data socket (--endpoint) and forwards postures,
skeletons, status and sensor readings to each browser unchanged, over a WebSocket. The
page needs nothing from the Internet (three.js ships with mocapd). It serves loopback
only unless --http names another address; the stream is read-only.

exit codes: 0 stopped by Ctrl-C or SIGTERM, 1 the HTTP address could not be bound,
2 bad usage."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--endpoint", default="tcp://127.0.0.1:7701", metavar="EP",
                        help="the daemon's data (publish) endpoint (default %(default)s)")
    parser.add_argument("--http", default="127.0.0.1:8080", metavar="HOST:PORT",
                        help="address of the page (default %(default)s; a bare port is on "
                             "loopback; port 0 takes a free one)")
    parser.add_argument("--curve", default=None, metavar="DIR",
                        help="CURVE key folder (mocapd keys) for a daemon off loopback")


def run(args: argparse.Namespace) -> int:
    if "://" not in args.endpoint:
        return fail(f"--endpoint {args.endpoint!r}: expected tcp://HOST:PORT "
                    f"(did you mean tcp://{args.endpoint}?)", 2)
    try:
        host, port = parse_http(args.http)
    except ValueError as exc:
        return fail(str(exc), 2)
    keys = None
    if args.curve is not None:
        from mocapd.protocol.schema import ProtocolError
        from mocapd.protocol.security import KeyFileError, load_client_keys

        try:
            keys = load_client_keys(args.curve)
        except (KeyFileError, OSError, ProtocolError, ValueError) as exc:
            return fail(f"--curve {args.curve}: {exc}", 2)
    # The arguments are good: only now the server (aiohttp, about 0.5 s to import).
    import zmq

    from mocapd.viewer.server import ViewerServer

    server = ViewerServer(args.endpoint, host, port, curve=keys)

    def started(url: str) -> None:
        print(f"mocapd view: {url} (bridge to {args.endpoint}; Ctrl-C stops)", flush=True)

    try:
        asyncio.run(server.serve(started))
    except OSError as exc:
        return fail(f"cannot serve on {args.http}: {exc.strerror or exc}", 1)
    except zmq.ZMQError as exc:
        return fail(f"cannot subscribe to {args.endpoint}: {exc}", 2)
    except KeyboardInterrupt:
        pass
    print("mocapd view: stopped", file=sys.stderr, flush=True)
    return 0
