"""``hilbridge config``: the effective rig of an experiment with the given settings, as TOML."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bridge.cli.common import add_param_args, fail
from bridge.experiments.contract import Options
from bridge.experiments.registry import (
    EXPERIMENTS,
    Compensation,
    RigSettings,
    Tuning,
    build_rig,
    changed_keys,
)
from bridge.rig.config import parse_sets
from firmware_sim.base import ParamError


def register(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser("config", help="print the effective rig config as TOML (what --config reads back)",
                       description="Print every parameter of EXPERIMENT's rig with the settings given, as a "
                                   "commented TOML file: `hilbridge run EXPERIMENT --config FILE` runs exactly "
                                   "that rig. Start a config of your own from it (examples/rig.toml is a "
                                   "shorter one).")
    c.add_argument("experiment", choices=sorted(EXPERIMENTS))
    c.add_argument("--compensation", choices=[m.value for m in Compensation], default=None)
    c.add_argument("--tuning", choices=[t.value for t in Tuning], default=None)
    c.add_argument("--tool", default=None, metavar="3.0mm|0.8mm")
    c.add_argument("--duration", type=float, default=None, metavar="SECONDS")
    c.add_argument("--seed", type=int, default=None)
    add_param_args(c)
    c.add_argument("--changed", action="store_true", help="only the values that differ from the defaults")
    c.add_argument("-o", "--output", type=Path, default=None, metavar="FILE", help="write here (default: stdout)")
    c.set_defaults(func=cmd_config)


def cmd_config(args: argparse.Namespace) -> int:
    try:
        rig, _ = build_rig(RigSettings(args.experiment, Options(args.compensation, args.tuning, args.tool),
                                       parse_sets(args.sets), args.config, args.seed, args.duration))
    except (ParamError, ValueError) as exc:
        return fail(str(exc))
    text = rig.config_toml([_command(args),
                            f"The rig of `hilbridge run {args.experiment}`"
                            + (": the values that differ from its defaults." if args.changed else ", every parameter."),
                            f"Run it with: hilbridge run {args.experiment} --config FILE"],
                           keys=changed_keys(rig) if args.changed else None)
    if args.output is None:
        sys.stdout.write(text)
    else:
        args.output.write_text(text)
    return 0


def _command(args: argparse.Namespace) -> str:
    """The command that printed this file (its first comment line)."""
    parts = ["hilbridge config", args.experiment]
    for opt in ("compensation", "tuning", "tool", "duration", "seed", "config"):
        if getattr(args, opt) is not None:
            parts.append(f"--{opt} {getattr(args, opt)}")
    parts += [f"--set {s}" for s in args.sets]
    return " ".join(parts + (["--changed"] if args.changed else []))
