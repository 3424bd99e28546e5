"""``hilbridge dbc``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bridge.cli.common import config_arg, fail, harness_or_fail
from protocols.errors import ProtocolError


def register(sub: argparse._SubParsersAction) -> None:
    d = sub.add_parser("dbc", help="write the DBC file of the harness (cantools, SavvyCAN, Wireshark …)")
    config_arg(d)
    d.add_argument("-o", "--output", type=Path, help="write here (default: standard output)")
    d.add_argument("--bus", help="only this bus's frames (one DBC per bus)")
    d.set_defaults(func=cmd_dbc)


def _write_text(text: str, output: Path | None) -> None:
    if output is None:
        sys.stdout.write(text)
    else:
        output.write_text(text, encoding="ascii")


# --- dbc, budget ----------------------------------------------------------------------------

def cmd_dbc(args: argparse.Namespace) -> int:
    from protocols.dbc import generate_dbc

    harness = harness_or_fail(args)
    if isinstance(harness, int):
        return harness
    try:
        text = generate_dbc(harness, bus=args.bus)
    except ProtocolError as exc:
        return fail(str(exc))
    _write_text(text, args.output)
    return 0
