"""``hilbridge sweep``: grids of runs on a process pool or a Dask cluster."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bridge.sweep.runner import INSTALL_HINT, SweepError, make_spec, parse_grid, run_sweep
from firmware_sim.base import ParamError

# --------------------------------------------------------------------------- CLI


def register(sub: argparse._SubParsersAction) -> None:
    from bridge.experiments.registry import EXPERIMENTS, Compensation

    p = sub.add_parser("sweep", help="run every combination of a parameter grid (process pool or Dask cluster)",
                       description="Run every combination of --grid values (x seeds 1..N) as independent "
                                   "`hilbridge run`s on the virtual transport, and write results.csv "
                                   "(+ results.parquet), per-run JSON and summary plots into --out. "
                                   "See docs/sweeps.md.")
    p.add_argument("experiment", choices=sorted(EXPERIMENTS))
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,…",
                   help="sweep parameter KEY over these values (repeatable: the sweep is every combination)")
    p.add_argument("--compensation", choices=[c.value for c in Compensation], default=None,
                   help="compensation mode of every run (or sweep pmac.compensation with --grid)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="fix a rig parameter for every run (see `hilbridge params`), repeatable")
    p.add_argument("--seeds", type=int, default=1, metavar="N", help="run every point with seeds 1..N (default 1)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="local worker processes (default: os.cpu_count(), at most the runs to do)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help=f"run on this Dask distributed cluster instead of locally ({INSTALL_HINT})")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="results directory")
    p.add_argument("--plots", type=Path, default=None, metavar="DIR", help="where the PNGs go (default DIR/plots)")
    p.add_argument("--metric", action="append", default=[], metavar="KEY",
                   help="summary key to plot (repeatable; default: the experiment's main numbers, e.g. the "
                        "profile errors of a groove or the positioning error and oscillation of feed-drive-step)")
    p.add_argument("--duration", type=float, default=None, metavar="SECONDS",
                   help="stop every run after this much simulated time")
    p.add_argument("--resume", action="store_true", help="skip runs already finished in --out")
    p.add_argument("--retry-failed", action="store_true", help="with --resume: rerun the runs that failed")
    p.add_argument("--record", action="store_true", help="record every run to DIR/recordings/<run_id>.mcap")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(args: argparse.Namespace) -> int:
    """Exit 0 if every run is ok, 1 if some failed (the table has them), 2 on bad input, 130 if interrupted."""
    from bridge.rig.config import parse_sets

    try:
        spec = make_spec(args.experiment, parse_grid(args.grid), compensation=args.compensation,
                         fixed=parse_sets(args.sets), seeds=args.seeds, duration_s=args.duration,
                         record=args.record)
        if args.retry_failed and not args.resume:
            raise SweepError("--retry-failed goes with --resume")
        result = run_sweep(spec, args.out, workers=args.workers, scheduler=args.scheduler, resume=args.resume,
                           retry_failed=args.retry_failed, plots_dir=args.plots, metrics=args.metric or None,
                           progress=not args.quiet, command=" ".join(["hilbridge", *sys.argv[1:]]))
    except (SweepError, ParamError) as exc:
        print(f"hilbridge sweep: error: {exc}", file=sys.stderr)
        return 2
    ran = f"ran {result.executed} on {result.engine}" if result.executed else "nothing left to run"
    print(f"{result.finished}/{result.total} runs finished ({result.skipped} skipped as already done, {ran}), "
          f"{result.failed} failed, {result.wall_time_s:.1f} s wall")
    print(f"table: {result.csv_path}" + (f", {result.parquet_path}" if result.parquet_path else ""))
    if result.parquet_note:
        print(result.parquet_note, file=sys.stderr)
    if result.plots:
        print(f"plots: {len(result.plots)} PNGs in {result.plots[0].parent}")
    for row in result.rows:
        if row.get("status") != "ok":
            print(f"failed {row['run_id']}: {row.get('error', '')}", file=sys.stderr)
    if result.interrupted:
        print(f"interrupted: {result.finished} of {result.total} runs are saved in {result.out_dir}/runs; "
              f"run the same command with --resume to finish", file=sys.stderr)
        return 130
    return 1 if result.failed else 0
