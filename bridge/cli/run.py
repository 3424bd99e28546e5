"""``hilbridge run``."""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

from bridge.cli.common import add_param_args, add_run_args, fail, realtime_options
from bridge.experiments.registry import EXPERIMENTS, Compensation, Tuning
from bridge.experiments.reports import ReportWarning
from bridge.rig.config import parse_sets
from bridge.rig.hardware import Hardware, load_hardware
from bridge.transports.busmap import Transport
from firmware_sim.base import ParamError


def register(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser("run", help="run an experiment with every device as its own node")
    r.add_argument("experiment", choices=sorted(EXPERIMENTS))
    r.add_argument("--compensation", choices=[c.value for c in Compensation], default=None,
                   help="compensation mode (thesis experiments)")
    r.add_argument("--tuning", choices=[t.value for t in Tuning], default=None,
                   help="feed-drive tuning (feed-drive experiments)")
    r.add_argument("--tool", default=None, metavar="3.0mm|0.8mm",
                   help="large-groove: 3.0mm = rough pass alone, 0.8mm = finish sweep over the rough section")
    r.add_argument("--transport", choices=[t.value for t in Transport], default=Transport.AUTO.value,
                   help="auto: vcan0 if present, else a hub started here; virtual: one process")
    r.add_argument("--duration", type=float, default=None, metavar="SECONDS",
                   help="stop after this much simulated time")
    add_param_args(r)
    r.add_argument("--seed", type=int, default=None)
    r.add_argument("--summary", type=Path, help="write the summary JSON here (before any report)")
    r.add_argument("--report", type=Path, metavar="DIR", help="write the figures and report.md here")
    r.add_argument("--record", type=Path, metavar="FILE.mcap", help="record every frame and signal to MCAP")
    r.add_argument("--hub", metavar="HOST:PORT", help="use a running hub instead of starting one")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    add_run_args(r)
    r.set_defaults(func=cmd_run)


def cmd_run(args: argparse.Namespace) -> int:
    # imported here: every command module is imported by every `hilbridge` process (node processes
    # too), and the run's machinery (recorder, real time, orchestration) is only this command's
    from bridge.experiments.run import run_experiment

    try:
        sets = parse_sets(args.sets)
        hub = None
        if args.hub:
            host, _, port = args.hub.rpartition(":")
            hub = (host or "127.0.0.1", int(port))
        hardware = load_hardware(args.config) if args.config is not None else Hardware()  # for real time
        if hardware.devices and not args.realtime:
            return fail(f"{args.config} maps devices to interfaces ([hardware]): that needs --realtime")
        if args.realtime and Transport(args.transport) is Transport.VIRTUAL:
            return fail("--realtime runs every node in its own process on the wall clock: use --transport hub "
                         "(or socketcan, or auto)")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ReportWarning)
            result = run_experiment(
                args.experiment, compensation=args.compensation, tuning=args.tuning, tool=args.tool,
                transport=Transport(args.transport), duration_s=args.duration, config=args.config,
                settings=sets, seed=args.seed, report_dir=args.report, summary_path=args.summary, record=args.record,
                hub_address=hub, show_progress=not args.quiet, realtime=realtime_options(args),
                hardware=hardware if args.realtime else None,
            )
    except (ParamError, ValueError) as exc:
        return fail(str(exc))
    for w in caught:
        print(f"hilbridge: warning: {w.message}", file=sys.stderr)
    errors = {n: k for n, k in result.summary.get("frame_errors", {}).items() if k}
    if errors:
        print(f"warning: {sum(errors.values())} received frames could not be used and were ignored "
              f"({', '.join(f'{n} {k}' for n, k in errors.items())}): IDs not in the harness or data that does "
              "not decode, from another sender on the bus; frame_errors in the summary", file=sys.stderr)
    print(json.dumps(result.summary, indent=2, default=float))
    return 0
