"""Throughput of ``hilbridge sweep`` (runs per minute) against the number of workers.

``python benchmarks/sweep_scaling.py [--workers 1,2,4] [--runs 8] [--duration 2] [--dask]``

The same grid (``--runs`` values of ``pmac.alpha`` on the linear groove, deflection
compensation, ``--duration`` simulated seconds each) is swept once per worker count on the
local process pool, each time into a fresh directory, so nothing is resumed. The fork server
is warmed up by a one-run sweep first, so every timed sweep pays the same start-up (its pool's
workers forking from the warmed server), which is counted: a sweep's wall time is what a user
waits for, from planning to the written table and plots. ``--dask`` adds the same sweep on a
loopback Dask ``LocalCluster`` with as many single-threaded worker processes as the largest
worker count (cluster start-up not counted; the connection is).

Printed per engine: wall time, runs/min, speed-up over the first worker count, parallel
efficiency (speed-up per added worker), the mean wall and CPU time of one run inside its
worker (the wall time grows when workers compete for cores, the CPU time should not),
"cores used" = the runs' CPU seconds / the sweep's wall seconds (what the sweep actually got
from the machine), the 1-minute load average after the sweep, and whether every engine
produced the same ``profile_sha256`` per run (it must: runs are independent and seeded).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bridge.sweep.runner import SweepResult, make_spec, parse_grid, run_sweep  # noqa: E402


def sweep_once(values: list[str], duration_s: float, out: Path, *, workers: int | None = None,
               scheduler: str | None = None) -> SweepResult:
    spec = make_spec("linear-groove", parse_grid([f"pmac.alpha={','.join(values)}"]), compensation="deflection",
                     duration_s=duration_s)
    return run_sweep(spec, out, workers=workers, scheduler=scheduler, progress=False, metrics=["max_abs_error_um"])


def row(label: str, workers: int, res: SweepResult, base: tuple[float, int] | None, load: float) -> dict[str, Any]:
    """``base`` = (runs/min, workers) of the reference sweep (None: this one is the reference)."""
    rate = 60.0 * res.executed / res.wall_time_s
    per_run = [float(r["run_wall_time_s"]) for r in res.rows if r.get("run_wall_time_s") is not None]
    cpu = [float(r["run_cpu_time_s"]) for r in res.rows if r.get("run_cpu_time_s") is not None]
    base_rate, base_workers = base if base is not None else (rate, workers)
    speedup = rate / base_rate
    return {"engine": label, "workers": workers, "runs": res.executed, "failed": res.failed,
            "wall_s": res.wall_time_s, "runs_per_min": rate, "speedup": speedup,
            "efficiency": speedup * base_workers / workers,
            "run_wall_s": sum(per_run) / len(per_run) if per_run else float("nan"),
            "run_cpu_s": sum(cpu) / len(cpu) if cpu else float("nan"), "cores": sum(cpu) / res.wall_time_s,
            "load": load}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts (default 1,2)")
    ap.add_argument("--runs", type=int, default=8, help="runs per sweep (default 8)")
    ap.add_argument("--duration", type=float, default=2.0, help="simulated seconds per run (default 2)")
    ap.add_argument("--dask", action="store_true", help="also run the sweep on a loopback Dask LocalCluster")
    args = ap.parse_args()
    counts = [int(w) for w in args.workers.split(",")]
    if args.runs < 1 or any(w < 1 for w in counts):
        ap.error("--runs and every --workers count must be >= 1")
    values = [f"{0.9 + 0.09 * i / max(1, args.runs - 1):.4f}" for i in range(args.runs)]
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} at start; "
          f"{args.runs} runs x {args.duration:g} s simulated (linear-groove, deflection)")
    rows: list[dict[str, Any]] = []
    hashes: dict[str, list[str]] = {}
    with tempfile.TemporaryDirectory(prefix="sweep-bench-") as tmp:
        sweep_once(values[:1], 0.05, Path(tmp) / "warmup", workers=1)  # starts the fork server
        base: tuple[float, int] | None = None
        for w in counts:
            res = sweep_once(values, args.duration, Path(tmp) / f"w{w}", workers=w)
            r = row("process pool", w, res, base, os.getloadavg()[0])
            base = base or (r["runs_per_min"], w)
            rows.append(r)
            hashes[f"pool {w}"] = [str(x.get("profile_sha256")) for x in res.rows]
        if args.dask:
            from distributed import LocalCluster

            n = max(counts)
            with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                              dashboard_address=None) as cluster:
                res = sweep_once(values, args.duration, Path(tmp) / "dask", scheduler=cluster.scheduler_address)
            rows.append(row("Dask LocalCluster", n, res, base, os.getloadavg()[0]))
            hashes["dask"] = [str(x.get("profile_sha256")) for x in res.rows]
    print(f"\nspeed-up: runs/min over the {counts[0]}-worker pool's; efficiency: speed-up x {counts[0]} / workers")
    print("| engine | workers | runs | failed | wall s | runs/min | speed-up | efficiency | wall s per run "
          "| CPU s per run | cores used | load avg |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['engine']} | {r['workers']} | {r['runs']} | {r['failed']} | {r['wall_s']:.1f} | "
              f"{r['runs_per_min']:.1f} | {r['speedup']:.2f} | {r['efficiency']:.2f} | {r['run_wall_s']:.2f} | "
              f"{r['run_cpu_s']:.2f} | {r['cores']:.2f} | {r['load']:.2f} |")
    same = len({tuple(h) for h in hashes.values()}) == 1
    print(f"\nsame profile_sha256 per run on every engine: {'yes' if same else 'NO'}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
