"""Real-time loop timing of the thesis rig: node processes on a hub, paced by the wall clock.

    python benchmarks/realtime_jitter.py                          # 60 s, three node processes on a hub
    python benchmarks/realtime_jitter.py --busy-core              # ... while a busy loop holds one core
    python benchmarks/realtime_jitter.py --colocated --busy-core  # PMAC + machine co-located, the DAQ external
    python benchmarks/realtime_jitter.py --seconds 10 --kill-daq-at 5
    python benchmarks/realtime_jitter.py --seconds 60 --json out.json --ordinary-scheduling

Runs what ``hilbridge run linear-groove --compensation deflection --realtime --transport hub``
runs (a hub, ``hilbridge node … --realtime`` per device, one shared epoch; here the hub is a
``hilbridge hub`` process of its own), with the groove made long enough to cut for the whole
run (``pmac.groove_length_mm`` = feed × seconds). With ``--colocated`` the PMAC and the machine
run co-located in one process (``hilbridge node pmac,machine``: in-process buses, only the
DAQ's wires on the hub) and the DAQ is a node process of its own on the hub: the external
device, as a real DAQ would be (``hilbridge run --external daq``). It prints the load average
and, on Linux, the hypervisor's steal time during the run (on a virtual machine a late wake-up
or a long cycle often has no cause inside it: the host ran something else), and per node:

* what the process got of SCHED_FIFO, CPU affinity, mlockall (by default every process asks
  for them where permitted; ``--ordinary-scheduling`` asks for none);
* loop period and jitter (wake − deadline) p50/p99/max in µs, work per cycle, overruns
  (work finished after the next deadline) and deadlines skipped;
* per input wire: link latency p50/p99 (arrival − (epoch + sample time)), frames, lost /
  duplicated / out-of-order frames, stale reads;
* the faults the run ended in (heartbeat lost, following error), none if it held;
* with ``--kill-daq-at T``: the DAQ process is killed (SIGKILL) T s after the epoch and the
  PMAC's and machine's heartbeat-loss detection time is printed (default 4 × 10 ms).

``--busy-core`` starts a process that spins (``while True: pass``, ordinary priority) for the
whole run: another user's job holding one of the cores. The targets (issue 14): 0 faults,
PMAC overruns <= 0.1 % of its cycles, PMAC jitter p99 <= 200 µs over 60 s with one core busy.
Exit status 1 if the run ended in a fault or a node failed.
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
from bridge.runtime.os_rt import DEFAULT_PRIORITIES  # noqa: E402
from bridge.runtime.realtime import RealtimeOptions, format_realtime  # noqa: E402
from bridge.runtime.results import EXIT_FAULT, run_faults  # noqa: E402
from bridge.transports.busmap import hub_map  # noqa: E402

#: The busy loop of ``--busy-core``: another user's job, ordinary priority, one core.
BUSY_LOOP = "while True:\n    pass\n"


def cpu_ticks() -> dict[str, int] | None:
    """Linux: the machine's CPU time so far, in clock ticks (``/proc/stat``'s ``cpu`` line), by kind.

    ``steal`` is time the hypervisor ran something else while a virtual CPU of this machine had
    work: a real-time loop cannot run then, whatever its priority. None where there is no
    ``/proc/stat``.
    """
    try:
        first = Path("/proc/stat").read_text().split("\n", 1)[0].split()
    except OSError:
        return None
    kinds = ("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal")
    return {k: int(v) for k, v in zip(kinds, first[1:], strict=False)}


def steal_note(before: dict[str, int] | None, after: dict[str, int] | None) -> str:
    """'steal 0.60 s of 130 CPU-s (0.46 %)' between two :func:`cpu_ticks` readings."""
    if before is None or after is None:
        return "steal time unknown"
    hz = os.sysconf("SC_CLK_TCK")
    d = {k: (after[k] - before[k]) / hz for k in after}
    total = sum(d.values())
    return f"hypervisor steal {d['steal']:.2f} s of {total:.0f} CPU-s ({100 * d['steal'] / max(total, 1e-9):.2f} %)"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=60.0, help="run length (simulated = wall) in s, default 60")
    p.add_argument("--spin-us", type=float, default=None, help="spin before each deadline (default 50)")
    p.add_argument("--cycle-us", action="append", default=[], metavar="NODE=US")
    p.add_argument("--kill-daq-at", type=float, default=None, metavar="T", help="kill the DAQ T s into the run")
    p.add_argument("--heartbeat-misses", type=int, default=None)
    p.add_argument("--rt-priority", action="append", default=[], metavar="NODE=N",
                   help="SCHED_FIFO priority of NODE (pmac, daq, machine, or hub), repeatable (default: "
                        + ", ".join(f"{k} {v}" for k, v in DEFAULT_PRIORITIES.items() if k != "feed_drive") + ")")
    p.add_argument("--cpus", action="append", default=[], metavar="NODE=LIST",
                   help="CPU affinity of NODE (or hub), e.g. machine=1, repeatable (default: all CPUs)")
    p.add_argument("--ordinary-scheduling", action="store_true",
                   help="no SCHED_FIFO and no mlockall for any process (the comparison)")
    p.add_argument("--busy-core", action="store_true", help="a busy-loop process holds one core for the whole run")
    p.add_argument("--colocated", action="store_true",
                   help="PMAC + machine co-located in one process, the DAQ as the external device on the hub")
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
    cpus = {n: v for n, _, v in (x.partition("=") for x in args.cpus)}
    hub_priority = None if args.ordinary_scheduling else prio.pop("hub", DEFAULT_PRIORITIES["hub"])
    hub_cpus = cpus.pop("hub", None)
    opts = RealtimeOptions(heartbeat_misses=args.heartbeat_misses, spin_us=args.spin_us, cycle_us=cycles,
                           rt_priority=prio, cpus=cpus, ordinary=args.ordinary_scheduling)
    groups = [["pmac", "machine"], ["daq"]] if args.colocated else [[n] for n in rig.spec.devices]
    args.workdir.mkdir(parents=True, exist_ok=True)
    busy = subprocess.Popen([sys.executable, "-c", BUSY_LOOP]) if args.busy_core else None
    try:
        time.sleep(1.0 if busy is not None else 0.0)  # let the busy loop take its core first
        load0 = os.getloadavg()
        ticks0 = cpu_ticks()
        t0 = time.perf_counter()
        out, hub_os = _run(rig, opts, groups, args.workdir, args.kill_daq_at, hub_priority, hub_cpus)
        wall = time.perf_counter() - t0
        steal = steal_note(ticks0, cpu_ticks())
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()
    print(f"# {platform.node()} {platform.machine()} {os.cpu_count()} CPUs, Python {platform.python_version()}, "
          f"load average before {load0[0]:.2f}, after {os.getloadavg()[0]:.2f}, {steal}"
          + (", one core held by a busy loop" if busy is not None else ""))
    print(f"# {args.seconds:g} s run ({wall:.1f} s wall including start-up), groove {length_mm:g} mm, transport hub, "
          f"processes {' | '.join('+'.join(g) for g in groups)}, options {opts}")
    print(f"hub: {hub_os}; CPU {CPU_S.get('hub', 0.0):.1f} s")
    for node, s in out.items():
        rt = s["realtime"]
        print(format_realtime(node, rt))
        if rt.get("os"):
            os_ = rt["os"]
            print(f"  os: SCHED_FIFO {os_['sched_fifo_priority']}, CPUs {os_['cpus']}, mlockall {os_['mlockall']}, "
                  f"gc {os_['gc']}" + (f", refused {os_['refused']}" if os_["refused"] else ""))
        label = next("+".join(g) for g in groups if node in g)
        if label in CPU_S:
            print(f"  process {label}: CPU {CPU_S[label]:.1f} s = {100 * CPU_S[label] / max(float(s['t_done_s']), 1e-9):.0f} "
                  "% of one core over the run (start-up included)")
        if args.kill_daq_at is not None:
            hb = rt["heartbeats"].get("daq")
            if hb is not None:
                print(f"  -> {node} noticed the killed DAQ after {hb['lost_after_ms']} ms of silence")
    faults = run_faults(out)
    pmac = out.get("pmac", {}).get("realtime")
    if pmac is not None:
        pct = 100 * pmac["overruns"] / max(1, pmac["cycles"])
        print(f"verdict: {len(faults)} fault(s){': ' + '; '.join(faults) if faults else ''}; PMAC overruns "
              f"{pmac['overruns']} of {pmac['cycles']} cycles = {pct:.3f} % (target <= 0.1 %), jitter p99 "
              f"{pmac['jitter_us']['p99']} us (target <= 200), t_done {out['pmac']['t_done_s']:.3f} of "
              f"{args.seconds:g} s")
    if args.json is not None:
        args.json.write_text(json.dumps({"hub": hub_os, "host_steal": steal,
                                         **{n: s["realtime"] for n, s in out.items()}}, indent=1) + "\n")
    return 1 if faults and args.kill_daq_at is None else 0


#: CPU seconds (user + system) each node process (and the hub) used, filled by :func:`_run`.
CPU_S: dict[str, float] = {}


def _run(rig: Any, opts: RealtimeOptions, groups: list[list[str]], workdir: Path, kill_daq_at: float | None,
         hub_priority: int | None, hub_cpus: str | None) -> tuple[dict[str, Any], dict[str, Any]]:
    """What ``hilbridge run --realtime`` does (a hub, the node processes, one shared epoch), spelled
    out with the hub as its own process (``hilbridge hub``) and so that a node can be killed
    mid-run; returns the nodes' statistics and what the hub got of SCHED_FIFO and affinity."""
    config = workdir / "rig.toml"
    config.write_text(rig.to_toml())
    for f in workdir.glob("*.json"):
        f.unlink()  # never report a previous run's node
    procs: dict[str, subprocess.Popen[str]] = {}
    hub = subprocess.Popen([sys.executable, "-m", "bridge.cli", "hub", "--port", "0"], stdout=subprocess.PIPE,
                           stderr=(workdir / "hub.stderr").open("w"), text=True)
    hub_os: dict[str, Any] = {"sched_fifo_priority": None, "cpus": None, "refused": {}}
    try:
        assert hub.stdout is not None
        port = int(hub.stdout.readline().rsplit(":", 1)[1])
        if hub_priority is not None:
            try:
                os.sched_setscheduler(hub.pid, os.SCHED_FIFO, os.sched_param(hub_priority))
                hub_os["sched_fifo_priority"] = hub_priority
            except PermissionError as exc:
                hub_os["refused"]["sched_fifo"] = str(exc)
        if hub_cpus:
            os.sched_setaffinity(hub.pid, {int(c) for c in hub_cpus.split(",")})
        hub_os["cpus"] = sorted(os.sched_getaffinity(hub.pid))
        busmap = hub_map(rig.harness, "127.0.0.1", port)
        for group in groups:
            label = "+".join(group)
            cmd = node_command(",".join(group), busmap, config, workdir, realtime=opts)
            procs[label] = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                            stderr=(workdir / f"{label}.stderr").open("w"), text=True)
        epoch = EpochGate(procs, next(iter(procs)), None).release()
        if epoch is None:
            raise SystemExit("a node exited before the start: " + ", ".join(
                f"{n}: {(workdir / f'{n}.stderr').read_text()[-500:]}" for n in procs))
        if kill_daq_at is not None:
            while time.monotonic_ns() < epoch + kill_daq_at * 1e9:
                time.sleep(0.001)  # real time: waiting on the wall clock is the point
            procs["daq"].kill()  # SIGKILL: no final heartbeat
        for label, proc in procs.items():
            _, status, usage = os.wait4(proc.pid, 0)  # the node's own CPU time
            proc.returncode = code = os.waitstatus_to_exitcode(status)
            CPU_S[label] = usage.ru_utime + usage.ru_stime
            if code not in (0, EXIT_FAULT) and not (label == "daq" and kill_daq_at is not None):
                raise SystemExit(f"node {label} exited with {code}: {(workdir / f'{label}.stderr').read_text()}")
        hub_usage = Path(f"/proc/{hub.pid}/stat").read_text().rsplit(")", 1)[1].split()
        CPU_S["hub"] = (int(hub_usage[11]) + int(hub_usage[12])) / os.sysconf("SC_CLK_TCK")
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
        hub.terminate()
        hub.wait(10)
    nodes = [n for g in groups for n in g]
    return {n: json.loads((workdir / f"{n}.json").read_text()) for n in nodes
            if (workdir / f"{n}.json").exists() and not (n == "daq" and kill_daq_at is not None)}, hub_os


if __name__ == "__main__":
    sys.exit(main())
