"""``hilbridge params``."""

from __future__ import annotations

import argparse

from bridge.experiments.registry import EXPERIMENTS, experiment_rig
from bridge.rig.config import make_rig
from bridge.rig.specs import THESIS_RIG


def register(sub: argparse._SubParsersAction) -> None:
    q = sub.add_parser("params", help="list every rig parameter with its unit, range and default")
    q.add_argument("--experiment", default="linear-groove", choices=sorted(EXPERIMENTS))
    q.add_argument("--markdown", action="store_true", help="as a Markdown table")
    q.set_defaults(func=cmd_params)


def cmd_params(args: argparse.Namespace) -> int:
    rig = experiment_rig(args.experiment) if args.experiment else make_rig(THESIS_RIG)
    decls = sorted(rig.params.decls.values(), key=lambda p: p.key)
    if args.markdown:
        print("| key | default | unit | range | meaning | source |")
        print("|---|---|---|---|---|---|")
        for p in decls:
            print(f"| `{p.key}` | {p.default!r} | {p.unit} | {p.range_text().replace('range ', '')} | "
                  f"{p.doc} | {p.source} |")
    else:
        for p in decls:
            print(f"{p.key:40s} {p.default!r:>14} {p.unit:8s} {p.range_text():30s} {p.doc}")
    return 0
