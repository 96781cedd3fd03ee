"""The mocapd command: finds every subcommand module in this package.

A subcommand is a module of ``mocapd.cli`` that defines

- ``COMMAND``: the name typed on the command line (``"eval-mocap"``),
- ``HELP``: one line for ``mocapd --help``,
- ``add_arguments(parser: argparse.ArgumentParser) -> None``,
- ``run(args: argparse.Namespace) -> int``: the exit code.

Adding a command means adding a module; this file never changes. Every parser is a
``MocapdParser`` (``_common``): usage errors are one line and a hint, mistyped commands,
choices and options get a "did you mean".

Exit codes scripts can rely on: 0 success, 1 the job failed (device, data),
2 bad usage or bad input file (argparse's own code for usage errors),
130 interrupted by Ctrl-C.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import importlib
import logging
import os
import pkgutil
import sys
from types import ModuleType
from typing import NoReturn

import mocapd
from mocapd.cli._common import MocapdParser, set_command_line, set_prog

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


def _command_modules() -> list[ModuleType]:
    import mocapd.cli as package

    modules = []
    for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda i: i.name):
        if info.name in ("main",) or info.name.startswith("_"):
            continue
        module = importlib.import_module(f"mocapd.cli.{info.name}")
        if hasattr(module, "COMMAND") and hasattr(module, "run"):
            modules.append(module)
    return modules


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The full argument parser with every subcommand registered; ``argv`` (the command
    line it will parse) lets a command list only what applies (the options of the
    ``--device`` typed)."""
    set_command_line(argv or [])
    parser = MocapdParser(
        prog="mocapd",
        description="Live motion-capture server: trackers in, blended postures out.",
    )
    parser.add_argument("--version", action="version", version=f"mocapd {mocapd.__version__}")
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in _command_modules():
        description = getattr(module, "DESCRIPTION", module.HELP)
        command_parser = sub.add_parser(module.COMMAND, help=module.HELP, description=description)
        module.add_arguments(command_parser)
        command_parser.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``mocapd`` console script."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not getattr(args, "_run", None):
        parser.print_help()
        return EXIT_USAGE
    set_prog(f"mocapd {args.command}")
    try:
        return int(args._run(args))
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        sys.stderr.close()
        return EXIT_OK


def console() -> NoReturn:
    """The ``mocapd`` console script (and ``python -m mocapd``): :func:`main`, then the
    process ends. Where numba was loaded (the compiled per-frame kernels, ``mocapd.jit``)
    the interpreter's own teardown of its modules takes about 0.3 s, so a stopped daemon
    would take that long to exit: the exit handlers run and the process ends without it
    (:func:`fast_exit`)."""
    try:
        code = main()
    except SystemExit as exc:  # a usage error (argparse exits)
        code = exc.code
    if "numba" in sys.modules:
        fast_exit(code)
    raise SystemExit(code)


def fast_exit(code: object) -> NoReturn:
    """End the process with ``code`` (as ``SystemExit`` reads it) after the exit handlers
    (``atexit``: logging's flush among them) and a flush of the standard streams, without
    the interpreter's teardown. Only for the end of a command, once it closed its files."""
    if code is None:
        status = EXIT_OK
    elif isinstance(code, int):
        status = code
    else:
        print(code, file=sys.stderr)
        status = EXIT_FAILURE
    run_handlers = getattr(atexit, "_run_exitfuncs", None)
    if run_handlers is not None:
        run_handlers()
    else:
        logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # closed, or a reader gone
            stream.flush()
    os._exit(status)
