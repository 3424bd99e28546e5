"""Simulated seconds per wall second of the 12 s linear groove, per way of running the rig.

    python benchmarks/rig_speed.py                 # direct, virtual, hub (+ socketcan if vcan0 is up)
    python benchmarks/rig_speed.py --duration 4 --only direct virtual
    python benchmarks/rig_speed.py --repeat 3      # each path three times, alternating; best and median

CPU s per simulated s counts this process (``time.process_time``) and the node and hub
processes a run starts (``RUSAGE_CHILDREN``, after they are waited for): the work of the
rig, whatever the other load on the machine, which only moves the wall time.

Baseline: the same three devices and the same virtual-time rules on a bus-free in-process
link (bridge.transports.direct.DirectBus). Every run must give the same profile hash (checked).
Multi-process wall times include starting the three node processes (imports) and the
boot barrier; `steady` subtracts the time to the first simulated second to show the
running rate.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bridge.analysis.groove import summarize
from bridge.experiments.registry import EXPERIMENTS, experiment_rig
from bridge.rig.orchestrate import run_rig
from bridge.transports.busmap import Transport, vcan_reason


def measure(transport: Transport, duration: float | None) -> dict[str, float | str]:
    rig = experiment_rig("linear-groove", compensation="deflection", duration_s=duration)
    marks: list[tuple[float, float]] = []
    c0, k0 = time.process_time(), resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    out = run_rig(rig, transport, progress=lambda t: marks.append((t, time.perf_counter() - t0)))
    wall = time.perf_counter() - t0
    k1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = time.process_time() - c0 + (k1.ru_utime - k0.ru_utime) + (k1.ru_stime - k0.ru_stime)
    s = summarize(EXPERIMENTS["linear-groove"], rig, out)
    first = next((w for t, w in marks if t >= 1.0), 0.0)
    steady = (out.sim_time_s - 1.0) / (wall - first) if wall > first else float("nan")
    return {"transport": transport.value, "sim_s": out.sim_time_s, "wall_s": wall, "cpu_s": cpu,
            "x_real_time": out.sim_time_s / wall, "steady_x_real_time": steady, "sha": s["profile_sha256"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=None, help="simulated seconds (default: the whole 12.2 s)")
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--repeat", type=int, default=1, help="runs per path, alternating (best and median)")
    args = ap.parse_args()
    names = args.only or ["direct", "virtual", "hub"] + (["socketcan"] if vcan_reason() is None else [])
    measure(Transport.DIRECT, 0.3)  # warm-up: imports and first-call costs stay out of the rows
    runs: dict[str, list[dict[str, float | str]]] = {n: [] for n in names}
    for _ in range(args.repeat):
        for n in names:
            runs[n].append(measure(Transport(n), args.duration))
    base = min(float(r["wall_s"]) for r in runs.get("direct", next(iter(runs.values()))))
    print(f"{'transport':12s} {'sim s':>7s} {'CPU s/sim s':>12s} {'wall s':>8s} {'x real time':>12s} "
          f"{'steady x':>9s} {'wall / direct':>14s}  profile" + ("   (best of runs; median)" if args.repeat > 1 else ""))
    for n, rs in runs.items():
        best = min(rs, key=lambda r: float(r["wall_s"]))
        cpu = [float(r["cpu_s"]) / float(r["sim_s"]) for r in rs]
        wall = [float(r["wall_s"]) for r in rs]
        med = f"   ({min(cpu):.3f}; {statistics.median(cpu):.3f} CPU, {statistics.median(wall):.2f} s wall)"
        print(f"{n:12s} {float(best['sim_s']):7.2f} {min(cpu):12.3f} {float(best['wall_s']):8.2f} "
              f"{float(best['x_real_time']):12.2f} {float(best['steady_x_real_time']):9.2f} "
              f"{float(best['wall_s']) / base:14.2f}  {str(best['sha'])[:12]}" + (med if args.repeat > 1 else ""))
    same = len({r["sha"] for rs in runs.values() for r in rs}) == 1
    print("profiles identical across transports:", same)
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
