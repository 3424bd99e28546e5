"""Peak resident memory of every process against run length, and of an idle rig with the host link.

    python benchmarks/memory.py                                  # 12 s vs 300 s groove (direct, hub), 10 min idle
    python benchmarks/memory.py --lengths 20 100 --transports direct --idle-s 0
    python benchmarks/memory.py --lengths --idle-s 600           # the idle host-link rig only
    python benchmarks/memory.py --record                         # the runs also record (+ the recording process)

**Run length.** ``hilbridge run linear-groove --compensation deflection --transport T --set
pmac.groove_length_mm=L --summary …`` as a user runs it, for each groove length L (20 mm =
the 12 s groove, 500 mm = 300 s at 100 mm/min) and transport T. Every Python process of the
run (the ``hilbridge run`` process — with the hub thread on the hub transport —, each
``hilbridge node`` process, the recording process) writes its own peak RSS
(``getrusage(RUSAGE_SELF).ru_maxrss``) when it exits: a ``sitecustomize`` module on
``PYTHONPATH`` (in a temporary directory) registers that at start-up, so nothing in the
software under test changes. The table gives each process's peak at every length and the
ratio longest / shortest (target: within 1.15).

**Idle host link.** A ``hilbridge hub`` process, ``hilbridge node machine`` and ``daq`` and
``hilbridge node pmac --host-link tcp`` (paced at real time, the controller waiting for a
host: no program runs, the machine and DAQ keep running) for ``--idle-s`` seconds of wall
time; every ``--sample-s`` the RSS (``VmRSS``) of each process. Growth = last sample /
the first after ``--warm-s`` − 1 (target: within ±10 %). A host-link query (``I10 #1P``)
at the start and the end checks the controller answers.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SITECUSTOMIZE = '''\
import atexit, json, os, resource, sys
_dir = os.environ.get("HILBRIDGE_BENCH_RSS_DIR")
if _dir:
    def _report_peak_rss():
        with open(os.path.join(_dir, f"{os.getpid()}.json"), "w") as f:
            json.dump({"argv": sys.argv, "peak_rss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}, f)
    atexit.register(_report_peak_rss)
'''


def _process_name(argv: list[str]) -> str:
    """'run', 'node pmac', 'recorder', … from a process's argv."""
    if argv and argv[0].endswith("recorder.py"):
        return "recorder"
    if "node" in argv:
        i = argv.index("node")
        return f"node {argv[i + 1]}" if i + 1 < len(argv) else "node"
    if "run" in argv:
        return "run"
    return Path(argv[0]).name if argv else "?"


def peak_rss_of_run(transport: str, length_mm: float, record: bool) -> dict[str, Any]:
    """Run one groove; {process: peak RSS MiB}, wall s, profile hash."""
    with tempfile.TemporaryDirectory(prefix="hilbridge-bench-mem-") as tmp:
        t = Path(tmp)
        (t / "site").mkdir()
        (t / "site" / "sitecustomize.py").write_text(SITECUSTOMIZE)
        (t / "rss").mkdir()
        env = {**os.environ, "HILBRIDGE_BENCH_RSS_DIR": str(t / "rss"),
               "PYTHONPATH": os.pathsep.join(p for p in (str(t / "site"), str(REPO),
                                                         os.environ.get("PYTHONPATH", "")) if p)}
        cmd = [sys.executable, "-m", "bridge.cli", "run", "linear-groove", "--compensation", "deflection",
               "--transport", transport, "--set", f"pmac.groove_length_mm={length_mm:g}",
               "--summary", str(t / "s.json"), "--quiet"]
        if record:
            cmd += ["--record", str(t / "run.mcap")]
        t0 = time.perf_counter()
        done = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        wall = time.perf_counter() - t0
        if done.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stderr[-2000:]}")
        summary = json.loads((t / "s.json").read_text())
        peaks: dict[str, float] = {}
        for f in (t / "rss").glob("*.json"):
            rep = json.loads(f.read_text())
            name = _process_name(rep["argv"])
            peaks[name] = max(peaks.get(name, 0.0), rep["peak_rss_kib"] / 1024)
    return {"transport": transport, "length_mm": length_mm, "sim_s": summary["sim_time_s"], "wall_s": wall,
            "peaks": peaks, "profile": summary["profile_sha256"]}


def _rss_mib(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def _query(port: int, line: bytes) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(line + b"\r")
        out = b""
        while not out.endswith(b"\x06") and b"\x07" not in out:
            chunk = s.recv(4096)
            if not chunk:
                break
            out += chunk
    return out


def idle_host_link(idle_s: float, sample_s: float, warm_s: float) -> dict[str, Any]:
    """The idle three-node rig with the PMAC host link: RSS of each process over time."""
    from bridge.rig.config import make_rig
    from bridge.rig.specs import THESIS_RIG
    from bridge.transports.busmap import hub_map

    procs: dict[str, subprocess.Popen[str]] = {}
    with tempfile.TemporaryDirectory(prefix="hilbridge-bench-idle-") as tmp:
        ready = Path(tmp) / "hub"
        try:
            procs["hub"] = subprocess.Popen([sys.executable, "-m", "bridge.cli", "hub", "--port", "0",
                                             "--ready-file", str(ready)], stdout=subprocess.DEVNULL,
                                            stderr=subprocess.DEVNULL, text=True, cwd=REPO)
            deadline = time.monotonic() + 60
            while not (ready.exists() and ready.read_text().strip()):
                if time.monotonic() > deadline or procs["hub"].poll() is not None:
                    raise SystemExit("the hub did not start")
                time.sleep(0.05)
            host, _, port = ready.read_text().strip().rpartition(":")
            busargs = hub_map(make_rig(THESIS_RIG).harness, host, int(port)).cli_args()
            for node in ("machine", "daq"):
                procs[node] = subprocess.Popen([sys.executable, "-m", "bridge.cli", "node", node, *busargs],
                                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, text=True,
                                               cwd=REPO)
            procs["pmac"] = subprocess.Popen([sys.executable, "-m", "bridge.cli", "node", "pmac", *busargs,
                                              "--host-link", "tcp"], stdout=subprocess.PIPE,
                                             stderr=subprocess.DEVNULL, text=True, cwd=REPO)
            assert procs["pmac"].stdout is not None
            first = procs["pmac"].stdout.readline().strip()
            m = re.fullmatch(r"tcp: 127\.0\.0\.1:(\d+)", first)
            if m is None:
                raise SystemExit(f"the PMAC's host link did not start: {first!r}")
            link = int(m.group(1))
            hello = _query(link, b"I10 #1P")
            t0 = time.monotonic()
            samples: list[tuple[float, dict[str, float | None]]] = []
            while True:
                now = time.monotonic() - t0
                samples.append((now, {n: _rss_mib(p.pid) for n, p in procs.items()}))
                dead = [n for n, p in procs.items() if p.poll() is not None]
                if dead:
                    raise SystemExit(f"{', '.join(dead)} ended during the idle session")
                if now >= idle_s:
                    break
                time.sleep(min(sample_s, max(0.0, idle_s - now)))
            bye = _query(link, b"I10 #1P")
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.send_signal(signal.SIGINT)
            for p in procs.values():
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
    rows = {}
    for n in procs:
        series = [(t, s[n]) for t, s in samples if s[n] is not None]
        warm = next(((t, v) for t, v in series if t >= warm_s), series[-1])
        last = series[-1]
        values = [v for t, v in series if t >= warm[0]]
        rows[n] = {"at_warm_mib": warm[1], "last_mib": last[1], "min_mib": min(values), "max_mib": max(values),
                   "growth": (last[1] - warm[1]) / warm[1] if warm[1] else float("nan")}
    return {"idle_s": samples[-1][0], "warm_s": warm_s, "rows": rows,
            "first_reply": hello.decode("ascii", "replace"), "last_reply": bye.decode("ascii", "replace")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lengths", nargs="*", type=float, default=[20.0, 500.0], metavar="MM",
                    help="groove lengths (mm; 100 mm/min: 20 = the 12 s groove, 500 = 300 s)")
    ap.add_argument("--transports", nargs="*", default=["direct", "hub"])
    ap.add_argument("--record", action="store_true", help="the runs also record to MCAP")
    ap.add_argument("--idle-s", type=float, default=600.0, help="idle host-link session, wall seconds (0: none)")
    ap.add_argument("--sample-s", type=float, default=10.0, help="RSS sampling period of the idle session")
    ap.add_argument("--warm-s", type=float, default=30.0, help="growth is measured from the first sample after this")
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args()
    results: dict[str, Any] = {"runs": [], "idle": None}
    ok = True
    for transport in args.transports:
        rows = [peak_rss_of_run(transport, length, args.record) for length in args.lengths]
        results["runs"] += rows
        if not rows:
            continue
        names = sorted({n for r in rows for n in r["peaks"]}, key=lambda n: (n != "run", n))
        print(f"\ntransport {transport}" + (" (recording)" if args.record else "") + ": peak RSS, MiB")
        head = "".join(f"  {r['sim_s']:7.1f} s" for r in rows)
        print(f"{'process':16s}{head}  {'ratio':>6s}")
        for n in names:
            vals = [r["peaks"].get(n, float("nan")) for r in rows]
            ratio = vals[-1] / vals[0] if vals[0] else float("nan")
            ok &= ratio <= 1.15
            print(f"{n:16s}" + "".join(f"  {v:9.1f}" for v in vals) + f"  {ratio:6.3f}")
        print(f"{'wall s':16s}" + "".join(f"  {r['wall_s']:9.1f}" for r in rows))
        print("profile sha256: " + ", ".join(f"{r['length_mm']:g} mm {r['profile'][:12]}" for r in rows))
    if args.idle_s > 0:
        idle = idle_host_link(args.idle_s, args.sample_s, args.warm_s)
        results["idle"] = idle
        print(f"\nidle rig with the PMAC host link: {idle['idle_s']:.0f} s of wall time, RSS MiB "
              f"(growth from {args.warm_s:g} s to the end)")
        print(f"{'process':10s} {'at warm':>8s} {'min':>8s} {'max':>8s} {'last':>8s} {'growth':>8s}")
        for n, r in idle["rows"].items():
            ok &= abs(r["growth"]) <= 0.10
            print(f"{n:10s} {r['at_warm_mib']:8.1f} {r['min_mib']:8.1f} {r['max_mib']:8.1f} {r['last_mib']:8.1f} "
                  f"{100 * r['growth']:7.1f}%")
        print(f"host link at the start: {idle['first_reply']!r}, at the end: {idle['last_reply']!r}")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1))
    print("\nwithin the targets (run-length ratio <= 1.15, idle growth within ±10 %):", ok)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
