"""Real-time loop timing of the thesis rig: three node processes on a hub, paced by the wall clock.

    python benchmarks/realtime_jitter.py                    # 60 s (60 s of wall time)
    python benchmarks/realtime_jitter.py --seconds 10 --kill-daq-at 5
    python benchmarks/realtime_jitter.py --seconds 60 --json out.json

Runs what ``hilbridge run linear-groove --compensation deflection --realtime --transport hub``
runs (a hub, ``hilbridge node … --realtime`` per device, one shared epoch; here the hub is a
``hilbridge hub`` process of its own),
with the groove made long enough to
cut for the whole run (``pmac.groove_length_mm`` = feed × seconds), and prints per node:

* loop period and jitter (wake − deadline) p50/p99/max in µs, work per cycle, overruns
  (work finished after the next deadline) and deadlines skipped;
* per input wire: link latency p50/p99 (arrival − (epoch + sample time)), frames, lost /
  duplicated / out-of-order frames, stale reads;
* with ``--kill-daq-at T``: the DAQ process is killed (SIGKILL) T s after the epoch and the
  PMAC's and machine's heartbeat-loss detection time is printed (default 4 × 10 ms).

The targets (issue 6): PMAC jitter p99 <= 200 µs and 0 overruns over 60 s; the DAQ's 1 ms
blocks (10 samples at 10 kHz) on time (0 overruns). A 12 s groove takes 12 s of wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bridge.experiments.registry import experiment_rig  # noqa: E402
from bridge.rig.orchestrate import node_command  # noqa: E402
from bridge.runtime.epoch import EpochGate  # noqa: E402
from bridge.runtime.realtime import RealtimeOptions, format_realtime  # noqa: E402
from bridge.transports.busmap import hub_map  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=60.0, help="run length (simulated = wall) in s, default 60")
    p.add_argument("--spin-us", type=float, default=None, help="spin before each deadline (default 50)")
    p.add_argument("--cycle-us", action="append", default=[], metavar="NODE=US")
    p.add_argument("--kill-daq-at", type=float, default=None, metavar="T", help="kill the DAQ T s into the run")
    p.add_argument("--heartbeat-misses", type=int, default=None)
    p.add_argument("--rt-priority", action="append", default=[], metavar="NODE=N",
                   help="run NODE (pmac, daq, machine, or hub) under SCHED_FIFO at priority N (root), repeatable")
    p.add_argument("--json", type=Path, default=None, help="write every node's real-time statistics here")
    p.add_argument("--workdir", type=Path, default=Path("/tmp/hilbridge-rt-bench"))
    args = p.parse_args()

    rig0 = experiment_rig("linear-groove")
    feed = rig0.params.f("pmac.feed_mm_per_min")
    length_mm = min(500.0, feed * (args.seconds + 2.0) / 60.0)
    rig = experiment_rig("linear-groove", compensation="deflection", duration_s=args.seconds,
                         values={"pmac.groove_length_mm": length_mm})
    cycles = {}
    for item in args.cycle_us:
        node, _, us = item.partition("=")
        cycles[node] = float(us)
    prio = {n: int(v) for n, _, v in (x.partition("=") for x in args.rt_priority)}
    hub_priority = prio.pop("hub", None)
    opts = RealtimeOptions(heartbeat_misses=args.heartbeat_misses, spin_us=args.spin_us, cycle_us=cycles,
                           rt_priority=prio)
    args.workdir.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    out = _run(rig, opts, args.workdir, args.kill_daq_at, hub_priority)
    wall = time.perf_counter() - t0
    print(f"# {platform.node()} {platform.machine()} {os.cpu_count()} CPUs, Python {platform.python_version()}, "
          f"load average before {load0[0]:.2f}, after {os.getloadavg()[0]:.2f}")
    print(f"# {args.seconds:g} s run ({wall:.1f} s wall including start-up), groove {length_mm:g} mm, "
          f"transport hub, options {opts}")
    for node, s in out.items():
        print(format_realtime(node, s["realtime"]))
        if node in CPU_S:
            print(f"  CPU {CPU_S[node]:.1f} s = {100 * CPU_S[node] / max(float(s['t_done_s']), 1e-9):.0f} % of one "
                  "core over the run (start-up included)")
        if args.kill_daq_at is not None:
            hb = s["realtime"]["heartbeats"].get("daq")
            if hb is not None:
                print(f"  -> {node} noticed the killed DAQ after {hb['lost_after_ms']} ms of silence")
    sim = max(float(s["t_done_s"]) for s in out.values())
    print(f"hub process: CPU {CPU_S.get('hub', 0.0):.1f} s = {100 * CPU_S.get('hub', 0.0) / sim:.0f} % of one core")
    if args.json is not None:
        args.json.write_text(json.dumps({n: s["realtime"] for n, s in out.items()}, indent=1) + "\n")
    return 0


#: CPU seconds (user + system) each node process used, filled by :func:`_run`.
CPU_S: dict[str, float] = {}


def _run(rig: Any, opts: RealtimeOptions, workdir: Path, kill_daq_at: float | None,
         hub_priority: int | None) -> dict[str, Any]:
    """What ``hilbridge run --realtime`` does (a hub, one process per node, shared epoch), spelled
    out with the hub as its own process (``hilbridge hub``) and so that a node can be killed
    mid-run; returns the nodes' statistics."""
    config = workdir / "rig.toml"
    config.write_text(rig.to_toml())
    procs: dict[str, subprocess.Popen[str]] = {}
    hub = subprocess.Popen([sys.executable, "-m", "bridge.cli", "hub", "--port", "0"], stdout=subprocess.PIPE,
                           stderr=(workdir / "hub.stderr").open("w"), text=True)
    try:
        assert hub.stdout is not None
        port = int(hub.stdout.readline().rsplit(":", 1)[1])
        if hub_priority is not None:
            os.sched_setscheduler(hub.pid, os.SCHED_FIFO, os.sched_param(hub_priority))
        busmap = hub_map(rig.harness, "127.0.0.1", port)
        for node in rig.spec.devices:
            cmd = node_command(node, busmap, config, workdir, realtime=opts)
            procs[node] = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                           stderr=(workdir / f"{node}.stderr").open("w"), text=True)
        epoch = EpochGate(procs, "pmac", None).release()
        if epoch is None:
            raise SystemExit("a node exited before the start: " + ", ".join(
                f"{n}: {(workdir / f'{n}.stderr').read_text()[-500:]}" for n in procs))
        if kill_daq_at is not None:
            while time.monotonic_ns() < epoch + kill_daq_at * 1e9:
                time.sleep(0.001)  # real time: waiting on the wall clock is the point
            procs["daq"].kill()  # SIGKILL: no final heartbeat
        for node, proc in procs.items():
            _, status, usage = os.wait4(proc.pid, 0)  # the node's own CPU time
            proc.returncode = code = os.waitstatus_to_exitcode(status)
            CPU_S[node] = usage.ru_utime + usage.ru_stime
            if code != 0 and not (node == "daq" and kill_daq_at is not None):
                raise SystemExit(f"node {node} exited with {code}: {(workdir / f'{node}.stderr').read_text()}")
        hub_usage = Path(f"/proc/{hub.pid}/stat").read_text().rsplit(")", 1)[1].split()
        CPU_S["hub"] = (int(hub_usage[11]) + int(hub_usage[12])) / os.sysconf("SC_CLK_TCK")
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
        hub.terminate()
        hub.wait(10)
    return {n: json.loads((workdir / f"{n}.json").read_text()) for n in procs
            if (workdir / f"{n}.json").exists() and not (n == "daq" and kill_daq_at is not None)}


if __name__ == "__main__":
    sys.exit(main())
