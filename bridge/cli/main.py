"""The ``hilbridge`` command line.

Each subcommand lives in its own module, which exposes ``register(subparsers)``:
it adds its parser and sets ``func`` (a callable taking the parsed namespace and
returning an exit code).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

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
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
