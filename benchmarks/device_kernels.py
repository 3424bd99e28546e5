"""CPU seconds per simulated second of the one-process rig, numpy path against compiled kernels.

    python benchmarks/device_kernels.py                       # 4 s of the linear groove, 3 rounds
    python benchmarks/device_kernels.py --duration 12.3 --repeat 2

Runs ``linear-groove --compensation deflection`` on the bus-free link (``--transport direct``)
alternately with the devices on the numpy path and on the compiled kernels
(:mod:`firmware_sim.kernels`), in one process (so imports and the kernels' compilation or
cache load stay out of the rows: each path runs once for 0.3 s first). Per run: process CPU
seconds (``time.process_time``) and wall seconds, each per simulated second; per path the
best (least disturbed) and the median run, and the ratio of the bests. The baseline is the
numpy path in the same invocation. Every run must give the same logs hash (checked: the
kernels are bit-identical to numpy).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bridge.analysis.hashing import logs_hash
from bridge.experiments.registry import experiment_rig
from bridge.rig.orchestrate import run_rig
from bridge.transports.busmap import Transport
from firmware_sim import kernels


def one(backend: str, duration_s: float) -> tuple[float, float, float, str]:
    """(sim s, CPU s, wall s, logs hash) of one run on ``backend``."""
    kernels.select(backend)
    rig = experiment_rig("linear-groove", compensation="deflection", duration_s=duration_s)
    c0, w0 = time.process_time(), time.perf_counter()
    out = run_rig(rig, Transport.DIRECT)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    return out.sim_time_s, cpu, wall, logs_hash(out.logs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=4.0, help="simulated seconds per run (default 4)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per path, alternating (default 3)")
    args = ap.parse_args()
    if not kernels.available():
        print("numba is not installed (or HILBRIDGE_KERNELS=numpy): nothing to compare", file=sys.stderr)
        return 2
    paths = ("numpy", "numba")
    t0 = time.perf_counter()
    for b in paths:  # warm-up: first-call costs, the kernels' compilation or cache load
        one(b, 0.3)
    print(f"warm-up (both paths, incl. compile or cache load): {time.perf_counter() - t0:.1f} s")
    rows: dict[str, list[tuple[float, float, float, str]]] = {b: [] for b in paths}
    for _ in range(args.repeat):
        for b in paths:
            r = one(b, args.duration)
            rows[b].append(r)
            print(f"  {b:6s} {r[0]:.2f} sim s: {r[1]:.2f} CPU s, {r[2]:.2f} wall s", flush=True)
    print(f"{'path':8s} {'CPU s/sim s best':>17s} {'median':>7s} {'wall s/sim s best':>18s} {'median':>7s} "
          f"{'x real time best':>17s}  logs")
    best: dict[str, float] = {}
    for b in paths:
        sim = rows[b][0][0]
        cpu = [r[1] / sim for r in rows[b]]
        wall = [r[2] / sim for r in rows[b]]
        best[b] = min(cpu)
        print(f"{b:8s} {min(cpu):17.3f} {statistics.median(cpu):7.3f} {min(wall):18.3f} "
              f"{statistics.median(wall):7.3f} {1.0 / min(wall):17.2f}  {rows[b][0][3][:12]}")
    print(f"compiled / numpy, CPU (best): {best['numba'] / best['numpy']:.2f}")
    same = len({r[3] for b in paths for r in rows[b]}) == 1
    print("logs identical on both paths:", same)
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
