"""``hilbridge report``."""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

from bridge.cli.common import fail
from bridge.experiments.reports import ReportError, ReportWarning, report_recording


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="a run's plots, summary and cross-correlation table from its recording")
    p.add_argument("recording", type=Path, metavar="FILE.mcap", help="a recording of `hilbridge run --record`")
    p.add_argument("-o", "--out", type=Path, metavar="DIR",
                   help="output directory (default: FILE-report next to the file)")
    p.set_defaults(func=cmd_report)


def cmd_report(args: argparse.Namespace) -> int:
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("ignore")  # truncation is reported by _usable_run, once
            warnings.simplefilter("always", ReportWarning)
            md = report_recording(args.recording, args.out)
    except ReportError as exc:
        return fail(str(exc))
    for w in caught:
        print(f"hilbridge: warning: {w.message}", file=sys.stderr)
    print(md)
    return 0
