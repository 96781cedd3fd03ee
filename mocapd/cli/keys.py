"""``mocapd keys``: make the CURVE key pairs that secure the control and PUB sockets."""

from __future__ import annotations

import argparse
from pathlib import Path

from mocapd.cli._common import fail

COMMAND = "keys"
HELP = "make CURVE server and client key pairs (ZeroMQ certificate files)"
DESCRIPTION = (
    "Make a CURVE server key pair and a client key pair in ZeroMQ's certificate format "
    "(NAME.key public, NAME.key_secret secret with mode 0600) and authorise the client "
    "(a copy of client.key in authorized_clients/, mode 0600; folders 0700, whatever the "
    "umask; an existing folder anyone may write in is refused). Give the daemon the server "
    "secret and the authorized_clients folder; give each application client.key_secret and "
    "server.key."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mocapd.protocol.security import default_key_dir

    parser.add_argument(
        "--dir", type=Path, default=None,
        help=f"folder for the key files (default {default_key_dir()})",
    )
    parser.add_argument(
        "--force", action="store_true", help="overwrite existing key files",
    )


def run(args: argparse.Namespace) -> int:
    from mocapd.protocol.security import KeyFileError, default_key_dir, make_keys

    directory = args.dir if args.dir is not None else default_key_dir()
    try:
        paths = make_keys(directory, force=args.force)
    except FileExistsError as exc:
        return fail(f"{exc} (use --force to replace them)")
    except KeyFileError as exc:
        return fail(str(exc))
    except OSError as exc:
        return fail(f"cannot write keys in {directory}: {exc}")
    print(f"server public key:  {paths.server_public}")
    print(f"server secret key:  {paths.server_secret}  (daemon only, mode 0600)")
    print(f"client public key:  {paths.client_public}")
    print(f"client secret key:  {paths.client_secret}  (application, mode 0600)")
    print(f"authorized clients: {paths.authorized_dir}  (mode 0700, keys 0600)")
    return 0
