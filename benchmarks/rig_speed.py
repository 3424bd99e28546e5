"""Simulated seconds per wall second of the 12 s linear groove, per way of running the rig.

    python benchmarks/rig_speed.py                 # direct, virtual, hub (+ socketcan if vcan0 is up)
    python benchmarks/rig_speed.py --duration 4 --only direct virtual

Baseline: the same three devices and the same virtual-time rules on a bus-free in-process
link (bridge.transports.direct.DirectBus). Every run must give the same profile hash (checked).
Multi-process wall times include starting the three node processes (imports) and the
boot barrier; `steady` subtracts the time to the first simulated second to show the
running rate.
"""

from __future__ import annotations

import argparse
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
    t0 = time.perf_counter()
    out = run_rig(rig, transport, progress=lambda t: marks.append((t, time.perf_counter() - t0)))
    wall = time.perf_counter() - t0
    s = summarize(EXPERIMENTS["linear-groove"], rig, out)
    first = next((w for t, w in marks if t >= 1.0), 0.0)
    steady = (out.sim_time_s - 1.0) / (wall - first) if wall > first else float("nan")
    return {"transport": transport.value, "sim_s": out.sim_time_s, "wall_s": wall,
            "x_real_time": out.sim_time_s / wall, "steady_x_real_time": steady, "sha": s["profile_sha256"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=None, help="simulated seconds (default: the whole 12.2 s)")
    ap.add_argument("--only", nargs="*", default=None)
    args = ap.parse_args()
    names = args.only or ["direct", "virtual", "hub"] + (["socketcan"] if vcan_reason() is None else [])
    measure(Transport.DIRECT, 0.3)  # warm-up: imports and first-call costs stay out of the rows
    rows = [measure(Transport(n), args.duration) for n in names]
    base = next((r for r in rows if r["transport"] == "direct"), rows[0])
    print(f"{'transport':12s} {'sim s':>7s} {'wall s':>8s} {'x real time':>12s} {'steady x':>9s} "
          f"{'wall / direct':>14s}  profile")
    for r in rows:
        print(f"{r['transport']:12s} {r['sim_s']:7.2f} {r['wall_s']:8.2f} {r['x_real_time']:12.2f} "
              f"{r['steady_x_real_time']:9.2f} {float(r['wall_s']) / float(base['wall_s']):14.2f}  {str(r['sha'])[:12]}")
    same = len({r["sha"] for r in rows}) == 1
    print("profiles identical across transports:", same)
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
