"""``hilbridge compare``."""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

from bridge.cli.common import fail
from bridge.experiments.reports import ReportError, ReportWarning, compare_runs


def register(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser("compare", help="overlay the profiles and errors of several runs")
    c.add_argument("runs", nargs="+", metavar="RUN",
                   help="a .mcap recording, a `hilbridge report`/`run --report` directory or a summary JSON")
    c.add_argument("-o", "--out", type=Path, default=Path("compare"), metavar="DIR",
                   help="output directory (default ./compare)")
    c.add_argument("--label", action="append", default=[], metavar="TEXT",
                   help="legend label of each RUN, in order (default: experiment, compensation, file name)")
    c.set_defaults(func=cmd_compare)


def cmd_compare(args: argparse.Namespace) -> int:
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("ignore")  # truncation is reported once, by the loader
            warnings.simplefilter("always", ReportWarning)
            md = compare_runs(args.runs, args.out, args.label)
    except ReportError as exc:
        return fail(str(exc))
    for w in caught:
        print(f"hilbridge: warning: {w.message}", file=sys.stderr)
    print(md)
    return 0
