"""``hilbridge budget``."""

from __future__ import annotations

import argparse
import sys

from bridge.cli.common import config_arg, fail, harness_or_fail
from protocols.errors import ProtocolError


def register(sub: argparse._SubParsersAction) -> None:
    b = sub.add_parser("budget", help="bus-load table: frames/s, bits/s and load of every bus and wire")
    config_arg(b)
    b.add_argument("--markdown", action="store_true", help="as a Markdown table")
    b.set_defaults(func=cmd_budget)


def cmd_budget(args: argparse.Namespace) -> int:
    from protocols.busload import bus_loads, check_harness, format_budget

    harness = harness_or_fail(args)
    if isinstance(harness, int):
        return harness
    sys.stdout.write(format_budget(bus_loads(harness), markdown=args.markdown))
    try:
        check_harness(harness)
    except ProtocolError as exc:
        return fail(str(exc), 1)
    return 0
