"""The ``hilbridge`` command line.

Each subcommand lives in its own module, which exposes ``register(subparsers)``:
it adds its parser and sets ``func`` (a callable taking the parsed namespace and
returning an exit code).

Every failure ends in one line on stderr, ``hilbridge: error: …`` saying what was wrong
and what to do, and a non-zero exit code: a :class:`~protocols.errors.HilbridgeError`
(exit 2 for bad input, 1 for a failed run) with its own message, an OS error (a file,
a socket) with its cause, anything else as an internal error to report. ``--debug``
(anywhere on the line) prints the traceback as well. A closed standard output
(``hilbridge params | head``) ends the command quietly.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import sys
import traceback
from collections.abc import Sequence

import can

from bridge.cli.common import DEBUG_ENV, debugging
from protocols.errors import HilbridgeError

#: Modules that register subcommands, in the order ``--help`` lists them.
COMMAND_MODULES: tuple[str, ...] = (
    "bridge.cli.node",
    "bridge.cli.run",
    "bridge.cli.params",
    "bridge.cli.config",
    "bridge.cli.hub",
    "bridge.cli.slcan_adapter",
    "bridge.cli.dbc",
    "bridge.cli.budget",
    "bridge.cli.decode",
    "bridge.cli.monitor",
    "bridge.cli.sweep",
    "bridge.cli.report",
    "bridge.cli.compare",
    "bridge.cli.doctor",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hilbridge",
        description="Hardware-in-the-loop CAN bridge: the Hood (2003) PMAC + dSPACE milling rig, emulated.",
    )
    from bridge.provenance import __version__

    parser.add_argument("--version", action="version", version=f"hilbridge {__version__}")
    parser.add_argument("--debug", action="store_true", default=False,
                        help="on an error, print the traceback as well as the one-line message")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    for command in sub.choices.values():  # `hilbridge run … --debug` as well as `hilbridge --debug run …`
        command.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                             help="on an error, print the traceback as well")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    if args.debug:
        os.environ[DEBUG_ENV] = "1"  # for fail() and the node processes of a run
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return _stdout_closed()
    except Exception as exc:  # every error ends in one line; --debug adds the traceback
        return report_error(exc, debug=debugging())


def report_error(exc: BaseException, *, debug: bool = False) -> int:
    """Print ``exc`` as one ``hilbridge: error:`` line (and its traceback if ``debug``); the exit code.

    2 for bad input (a HilbridgeError that is a ValueError), 1 otherwise.
    """
    if debug:
        traceback.print_exception(exc, file=sys.stderr)
        if isinstance(exc, HilbridgeError) and exc.detail:
            print(exc.detail.rstrip(), file=sys.stderr)
    print(f"hilbridge: error: {error_line(exc)}", file=sys.stderr)
    return 2 if isinstance(exc, HilbridgeError) and isinstance(exc, ValueError) else 1


def error_line(exc: BaseException) -> str:
    """The one line an exception becomes: its own words for ours, the cause and a next step for others."""
    if isinstance(exc, HilbridgeError):
        text = str(exc).strip()
        lines = [ln for ln in text.splitlines() if ln.strip()]
        if len(lines) > 1:  # e.g. a node's stderr tail: keep the first line and the last words
            text = f"{lines[0]} … {lines[-1].strip()}"
        return text or type(exc).__name__
    if isinstance(exc, can.CanError):
        return f"CAN interface: {exc} (check the interface and channel; `hilbridge doctor` checks the setup)"
    if isinstance(exc, RecursionError):
        return ("input nested too deeply to read (Python's recursion limit): flatten it "
                "(a rig TOML needs two levels of tables at most)")
    if isinstance(exc, MemoryError):
        return "out of memory: give a smaller input (or a shorter --duration)"
    if isinstance(exc, OSError):
        where = f"{exc.filename}: " if exc.filename is not None else ""
        why = exc.strerror or str(exc) or type(exc).__name__
        hint = _OS_HINTS.get(exc.errno or 0, "check the path, the device or the address")
        return f"{where}{why} ({hint})"
    detail = str(exc).splitlines()[0] if str(exc) else ""
    return (f"unexpected {type(exc).__name__}{': ' + detail if detail else ''} "
            "(a bug in hilbridge: rerun with --debug and report the traceback)")


_OS_HINTS = {
    errno.ENOENT: "check the path",
    errno.EISDIR: "give a file, not a directory",
    errno.ENOTDIR: "a directory in the path is a file",
    errno.EACCES: "check the permissions",
    errno.EPERM: "check the permissions (real-time priorities need root or CAP_SYS_NICE)",
    errno.ECONNREFUSED: "nothing listens there: start it first (e.g. `hilbridge hub`) or check HOST:PORT",
    errno.EADDRINUSE: "the port is taken: choose another (0 = any free port)",
    errno.ENODEV: "no such interface: create it (docs/transports.md) or choose another transport",
    errno.ENOSPC: "the disk is full",
    errno.EMFILE: "too many open files: raise `ulimit -n`",
}


def _stdout_closed() -> int:
    """Standard output was closed by its reader (``| head``): stop quietly, exit 0.

    stdout is pointed at /dev/null so that the interpreter's final flush does not fail again.
    """
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
