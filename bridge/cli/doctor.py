"""``hilbridge doctor``: check that a rig's interfaces open, bitrates match and its buses fit."""

from __future__ import annotations

import argparse
from pathlib import Path

from bridge.cli.common import fail
from firmware_sim.base import ParamError


def register(sub: argparse._SubParsersAction) -> None:
    d = sub.add_parser("doctor", help="check that a rig's interfaces open, bitrates match and its buses fit")
    d.add_argument("--config", type=Path, help="rig TOML file (parameters and an optional [hardware] table)")
    d.add_argument("--experiment", default="linear-groove", help="experiment whose rig is checked")
    d.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="set a rig parameter, repeatable")
    d.add_argument("--no-host", action="store_true", help="skip the host checks (hub, vcan, load)")
    d.add_argument("--timeout", type=float, default=2.0, metavar="S", help="seconds to wait for a network interface")
    d.set_defaults(func=cmd_doctor)


def cmd_doctor(args: argparse.Namespace) -> int:
    from bridge.diagnostics.doctor import Status, report, run_doctor
    from bridge.rig.config import parse_sets

    try:
        values = parse_sets(args.sets)
    except ParamError as exc:
        return fail(str(exc))
    checks = run_doctor(args.config, experiment=args.experiment, values=values, host=not args.no_host,
                        timeout_s=args.timeout)
    print(report(checks), end="")
    return 1 if any(c.status is Status.FAIL for c in checks) else 0
