"""Simulated seconds per wall second and CPU seconds per simulated second of the linear groove, per way of running the rig.

    python benchmarks/rig_speed.py                 # direct, virtual, hub (+ socketcan if vcan0 is up)
    python benchmarks/rig_speed.py --duration 4 --only direct virtual hub --repeat 3

Baseline: the same three devices and the same virtual-time rules on a bus-free in-process
link (bridge.transports.direct.DirectBus). Every run must give the same profile hash (checked).
Per row:

* ``x real time``: simulated / wall seconds of the whole run, start-up included (multi-process
  rows start three node processes: imports, the boot barrier); ``steady x`` leaves out the
  time to the first simulated second;
* ``CPU s / sim s``: CPU seconds of the simulation loops per simulated second. In one process
  the run's own CPU time (rig built); across processes the sum of the node processes' loop CPU
  (``loop_cpu_s`` of their statistics, start-up left out) plus the hub's thread;
* ``wake-ups / period``: voluntary context switches of the node processes and the hub per
  752 Hz servo period (how often a process slept and was woken for frames).

``--repeat N`` runs every row N times in turn and prints each run and the best (least
disturbed) of each row: on a shared machine the spread between identical runs is large.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bridge.analysis.groove import summarize
from bridge.experiments.registry import EXPERIMENTS, experiment_rig
from bridge.rig.orchestrate import run_rig
from bridge.transports.busmap import Transport, vcan_reason
from bridge.transports.hub import HubServer

SERVO_HZ = 752.0


def _thread_vcsw(tid: int | None) -> int:
    if tid is None:
        return 0
    try:
        for line in Path(f"/proc/self/task/{tid}/status").read_text().splitlines():
            if line.startswith("voluntary_ctxt_switches"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def measure(transport: Transport, duration: float | None) -> dict[str, Any]:
    rig = experiment_rig("linear-groove", compensation="deflection", duration_s=duration)
    marks: list[tuple[float, float]] = []
    hub = HubServer(port=0) if transport is Transport.HUB else None
    hub_address = None
    if hub is not None:
        hub_address = ("127.0.0.1", hub.start())
    try:
        tid = hub.thread_id if hub is not None else None
        hub_cpu0 = hub.thread_cpu_s() if hub is not None else 0.0
        hub_vcsw0 = _thread_vcsw(tid)
        ch0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu0 = time.process_time()
        t0 = time.perf_counter()
        out = run_rig(rig, transport, hub_address=hub_address,
                      progress=lambda t: marks.append((t, time.perf_counter() - t0)))
        wall = time.perf_counter() - t0
        cpu_in_process = time.process_time() - cpu0
        ch1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        hub_cpu = (hub.thread_cpu_s() if hub is not None else 0.0) - hub_cpu0
        hub_vcsw = _thread_vcsw(tid) - hub_vcsw0
    finally:
        if hub is not None:
            hub.stop()
    s = summarize(EXPERIMENTS["linear-groove"], rig, out)
    first = next((w for t, w in marks if t >= 1.0), 0.0)
    steady = (out.sim_time_s - 1.0) / (wall - first) if wall > first else float("nan")
    periods = out.sim_time_s * SERVO_HZ
    if transport in (Transport.DIRECT, Transport.VIRTUAL):
        cpu, wakes = cpu_in_process, float("nan")
    else:
        cpu = sum(float(st.get("loop_cpu_s", 0.0)) for st in out.stats.values()) + hub_cpu
        wakes = (ch1.ru_nvcsw - ch0.ru_nvcsw + hub_vcsw) / periods
    return {"transport": transport.value, "sim_s": out.sim_time_s, "wall_s": wall, "x_real_time": out.sim_time_s / wall,
            "steady_x_real_time": steady, "cpu_per_sim_s": cpu / out.sim_time_s, "wakes_per_period": wakes,
            "sha": s["profile_sha256"]}


def _row(r: dict[str, Any], base_wall: float) -> str:
    wakes = "" if r["wakes_per_period"] != r["wakes_per_period"] else f"{r['wakes_per_period']:.1f}"
    return (f"{r['transport']:12s} {r['sim_s']:7.2f} {r['wall_s']:8.2f} {r['x_real_time']:12.2f} "
            f"{r['steady_x_real_time']:9.2f} {r['cpu_per_sim_s']:14.3f} {wakes:>16s} "
            f"{r['wall_s'] / base_wall:14.2f}  {str(r['sha'])[:12]}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=None, help="simulated seconds (default: the whole 12.2 s)")
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--repeat", type=int, default=1, help="run every row this many times, in turn")
    args = ap.parse_args()
    names = args.only or ["direct", "virtual", "hub"] + (["socketcan"] if vcan_reason() is None else [])
    measure(Transport.DIRECT, 0.3)  # warm-up: imports and first-call costs stay out of the rows
    runs: dict[str, list[dict[str, Any]]] = {n: [] for n in names}
    head = (f"{'transport':12s} {'sim s':>7s} {'wall s':>8s} {'x real time':>12s} {'steady x':>9s} "
            f"{'CPU s / sim s':>14s} {'wake-ups/period':>16s} {'wall / direct':>14s}  profile")
    print(f"# {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}")
    print(head)
    for _ in range(args.repeat):
        for n in names:
            r = measure(Transport(n), args.duration)
            runs[n].append(r)
            base = min((x["wall_s"] for x in runs.get("direct", [])), default=r["wall_s"])
            print(_row(r, base), flush=True)
    if args.repeat > 1:
        print("best of each:")
        best = {n: min(rs, key=lambda x: x["wall_s"]) for n, rs in runs.items()}
        base = best.get("direct", next(iter(best.values())))["wall_s"]
        print(head)
        for r in best.values():
            print(_row(r, base))
    print(f"# load average after {os.getloadavg()[0]:.2f}")
    same = len({r["sha"] for rs in runs.values() for r in rs}) == 1
    print("profiles identical across transports:", same)
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
