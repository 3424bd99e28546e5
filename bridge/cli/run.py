"""``hilbridge run``."""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

from bridge.cli.common import (
    add_param_args,
    add_run_args,
    fail,
    port_number,
    prepare_config,
    realtime_options,
)
from bridge.experiments.registry import EXPERIMENTS, Compensation, Tuning
from bridge.experiments.reports import ReportWarning
from bridge.recording.format import TIME_ORIGINS, RecordingError
from bridge.recording.live import DEFAULT_PORT
from bridge.rig.config import parse_sets
from bridge.runtime.results import EXIT_FAULT, RunError, json_text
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
    r.add_argument("--time-origin", choices=TIME_ORIGINS, default="wall",
                   help="the recording's log times count from the wall clock at the start (wall, default: a viewer "
                        "shows when the run happened) or from zero (log time = virtual time); messages keep the "
                        "virtual time either way")
    r.add_argument("--live", nargs="?", type=port_number, const=DEFAULT_PORT, default=None, metavar="PORT",
                   help=f"serve the run to Foxglove as it goes (WebSocket on 127.0.0.1:PORT, default {DEFAULT_PORT}; "
                        "0: any free port): the recording's topics and /plot/* (needs the live extra)")
    r.add_argument("--hub", metavar="HOST:PORT", help="use a running hub instead of starting one")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    add_run_args(r)
    r.set_defaults(func=cmd_run)


def _say_live(url: str) -> None:
    print(f"live view: {url} (Foxglove: Open connection, Foxglove WebSocket; layout docs/foxglove-layout.json)",
          file=sys.stderr, flush=True)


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
        _, hardware = prepare_config(args.config)  # a [hardware] table is for real time
        realtime = realtime_options(args)  # refuses real-time options without --realtime
        hardware = hardware.with_external(list(args.external))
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
                hub_address=hub, show_progress=not args.quiet, realtime=realtime,
                hardware=hardware if args.realtime else None, time_origin=args.time_origin,
                live_port=args.live, on_live=_say_live,
            )
    except (ParamError, ValueError, RecordingError) as exc:
        return fail(str(exc))
    except RunError as exc:
        return fail(str(exc), code=1)
    for w in caught:
        print(f"hilbridge: warning: {w.message}", file=sys.stderr)
    summary = result.summary
    errors = {n: k for n, k in summary.get("frame_errors", {}).items() if k}
    if errors:
        print(f"hilbridge: warning: {sum(errors.values())} received frames could not be used and were ignored "
              f"({', '.join(f'{n} {k}' for n, k in errors.items())}): IDs not in the harness or data that does "
              "not decode, from another sender on the bus; frame_errors in the summary", file=sys.stderr)
    print(json_text(summary))
    faults = summary.get("faults") or []
    if faults:
        print(f"hilbridge: the run ended in a fault ({len(faults)} report(s)); the summary is written:", file=sys.stderr)
        for line in faults:
            print(f"  {line}", file=sys.stderr)
        return EXIT_FAULT
    return 0
