"""``mocapd relay``: an XSUB/XPUB proxy fanning several daemons out to many subscribers."""

from __future__ import annotations

import argparse
import sys
import time

from mocapd.cli._common import endpoint, fail, non_negative_int, positive_seconds

COMMAND = "relay"
HELP = "relay the data of several daemons to many subscribers (ZeroMQ XSUB/XPUB proxy)"
DESCRIPTION = """\
Connect to the data endpoint of every daemon given with --xsub and bind one endpoint
(--xpub) that subscribers use as if it were a daemon: frames pass unchanged,
subscriptions travel up to the daemons (a late joiner still gets the skeletons).
Agent names must be unique across the daemons. Runs until Ctrl-C (or --seconds), then
closes its sockets and prints what it forwarded (SIGTERM does the same).

Binding --xpub off loopback needs CURVE server keys (--curve DIR, made by 'mocapd keys';
only the clients whose keys are in DIR/authorized_clients get data).

  mocapd relay --xsub tcp://10.0.0.5:7701,tcp://10.0.0.6:7701 --xpub tcp://127.0.0.1:7801

exit codes: 0 stopped cleanly, 2 bad usage (endpoints, keys, address in use)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--xsub", required=True, action="append", metavar="EP[,EP...]",
                        help="daemon data endpoints to connect to (comma-separated, repeatable)")
    parser.add_argument("--xpub", required=True, type=endpoint, metavar="EP",
                        help="endpoint to bind for subscribers (e.g. tcp://127.0.0.1:7801)")
    parser.add_argument("--seconds", type=positive_seconds, default=None,
                        help="stop after this many seconds (default: until Ctrl-C)")
    parser.add_argument("--curve", default=None, metavar="DIR",
                        help="CURVE server keys for --xpub (DIR/server.key_secret, "
                             "DIR/authorized_clients)")
    parser.add_argument("--upstream-curve", default=None, metavar="DIR",
                        help="CURVE client keys for daemons that require them "
                             "(DIR/client.key_secret, DIR/server.key)")
    parser.add_argument("--sndhwm", type=non_negative_int, default=10_000,
                        help="messages queued per subscriber before ZeroMQ drops (default "
                             "%(default)s)")


def upstream_endpoints(values: list[str]) -> list[str]:
    """The endpoints of the repeatable, comma-separated ``--xsub`` values (in order, once)."""
    out: list[str] = []
    for value in values:
        for item in value.split(","):
            ep = item.strip()
            if ep and ep not in out:
                out.append(ep)
    return out


def run(args: argparse.Namespace) -> int:
    import zmq

    from mocapd.apps.relay import Relay
    from mocapd.cli.watch import sigterm_as_ctrl_c
    from mocapd.protocol.security import (
        AUTHORIZED_DIR,
        KeyFileError,
        load_client_keys,
        load_server_keys,
    )

    upstream = upstream_endpoints(args.xsub)
    if not upstream:
        return fail("--xsub names no endpoint", 2)
    for ep in upstream:
        try:
            endpoint(ep)
        except argparse.ArgumentTypeError as exc:
            return fail(f"--xsub: {exc}", 2)
    try:
        server_keys = None if args.curve is None else load_server_keys(args.curve)
        upstream_keys = (None if args.upstream_curve is None
                         else load_client_keys(args.upstream_curve))
    except KeyFileError as exc:
        return fail(str(exc), 2)
    authorized = None if args.curve is None else f"{args.curve}/{AUTHORIZED_DIR}"
    try:
        relay = Relay(upstream, args.xpub, server_keys=server_keys, authorized_dir=authorized,
                      upstream_keys=upstream_keys, sndhwm=args.sndhwm)
    except (ValueError, KeyFileError) as exc:
        return fail(f"cannot start the relay: {exc}", 2)
    except zmq.ZMQError as exc:  # an endpoint in use: the job cannot run here (as `run`)
        return fail(f"cannot start the relay: {exc}", 1)
    print(f"mocapd relay: {', '.join(upstream)} -> {relay.endpoint}", file=sys.stderr,
          flush=True)
    relay.start()
    deadline = None if args.seconds is None else time.monotonic() + args.seconds
    try:
        with sigterm_as_ctrl_c():
            while deadline is None or time.monotonic() < deadline:
                time.sleep(0.5 if deadline is None
                           else min(0.5, max(0.0, deadline - time.monotonic())))
    except KeyboardInterrupt:
        pass
    finally:
        relay.stop()
    s = relay.stats
    print(f"mocapd relay: forwarded {s.messages} messages ({s.bytes} bytes) from the daemons, "
          f"{s.subscriptions} subscription messages to them", file=sys.stderr)
    return 0
