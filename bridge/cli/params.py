"""``hilbridge params``."""

from __future__ import annotations

import argparse

from bridge.experiments.registry import EXPERIMENTS, experiment_rig
from firmware_sim.base import Param, ParamValue


def register(sub: argparse._SubParsersAction) -> None:
    q = sub.add_parser("params", help="list every rig parameter with its type, unit, range and default")
    which = q.add_mutually_exclusive_group()
    which.add_argument("--experiment", default="linear-groove", choices=sorted(EXPERIMENTS),
                       help="the experiment's parameters, with its presets as defaults (default linear-groove)")
    which.add_argument("--all", action="store_true",
                       help="every experiment's parameters in one list, with the experiments each belongs to")
    q.add_argument("--markdown", action="store_true", help="as a Markdown table")
    q.set_defaults(func=cmd_params)


def _default_text(v: ParamValue) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v) if isinstance(v, str) else f"{v:g}" if isinstance(v, float) else str(v)


def cmd_params(args: argparse.Namespace) -> int:
    rows: list[tuple[Param, ParamValue, str]] = []  # (declaration, default, experiments)
    if args.all:
        found: dict[str, tuple[Param, list[str]]] = {}
        for name, exp in EXPERIMENTS.items():
            for p in exp.spec.declarations():
                found.setdefault(p.key, (p, []))[1].append(name)
        for key in sorted(found):
            p, where = found[key]
            rows.append((p, p.default, "all" if len(where) == len(EXPERIMENTS) else ", ".join(where)))
    else:
        rig = experiment_rig(args.experiment)  # its presets are its defaults
        rows = [(p, rig.params[p.key], args.experiment) for p in sorted(rig.params.decls.values(), key=lambda p: p.key)]
    if args.markdown:
        extra = " experiments |" if args.all else ""
        print(f"| key | type | default | unit | range | meaning | source |{extra}")
        print("|---|---|---|---|---|---|---|" + ("---|" if args.all else ""))
        for p, default, names in rows:
            tail = f" {names} |" if args.all else ""
            print(f"| `{p.key}` | {p.type_name} | `{_default_text(default)}` | {p.unit} | "
                  f"{p.range_text().replace('range ', '')} | {p.doc} | {p.source} |{tail}")
        return 0
    for p, default, names in rows:
        tail = f"  [{names}]" if args.all else ""
        print(f"{p.key:42s} {p.type_name:5s} {_default_text(default):>14} {p.unit:8s} "
              f"{p.range_text().replace('range ', ''):28s} {p.doc}{tail}")
    return 0
