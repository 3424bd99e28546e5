"""The hub under attack for N minutes while rig runs go through it: results must not change.

    python benchmarks/hub_soak.py --minutes 10 --rig-duration 0.2 --json soak.json
    python benchmarks/hub_soak.py --minutes 1 --idle 100            # a quick look

One ``hilbridge hub`` process on loopback. First a clean rig run through it (nothing else
connected): ``hilbridge run linear-groove --transport hub --hub 127.0.0.1:PORT --duration D``;
its profile and logs hashes are the reference. Then, for ``--minutes``, rig runs one after the
other through the same hub while these attack it, each reconnecting whenever the hub drops it:

* a client that never reads: it joins the rig's ``sensor`` channel in raw mode (every rig
  frame is queued for it) and sends ``< echo >`` floods whose replies it never takes;
* a flood client on its own channel: valid frames, echoes and a malformed command in every
  batch (so the hub keeps dropping it for bad commands), ``--flood-rate`` lines a second;
* ``--idle`` connections that never open a channel (the hub closes them after its idle
  timeout, or to make room when full; they come back).

Checked: every rig run exits 0 and its profile and logs hashes equal the reference; the hub's resident
memory (VmRSS, sampled every second) stays bounded — its peak in the last third of the soak is
no higher than in the first third plus a margin (no growth); its log has no traceback. Reported:
runs, hashes, RSS start/peak/end and per third, the hub's CPU seconds, how often each attacker
was dropped, the lines the flood client got through, the hub's log lines by level.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import selectors
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
HOST = "127.0.0.1"  # loopback only
_RSS_MARGIN_MIB = 16.0


def _rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _connect(port: int, timeout_s: float = 5.0) -> socket.socket:
    s = socket.create_connection((HOST, port), timeout=timeout_s)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s


def _read_until(s: socket.socket, marker: bytes, limit: int = 1 << 16) -> bytes:
    buf = b""
    while marker not in buf and len(buf) < limit:
        chunk = s.recv(4096)
        if not chunk:
            raise ConnectionError("closed")
        buf += chunk
    return buf


@dataclass
class Attack:
    """One attacker's tallies (written by its thread)."""

    name: str
    connects: int = 0
    dropped: int = 0
    lines_sent: int = 0
    notes: list[str] = field(default_factory=list)


def never_reads(port: int, stop: threading.Event, tally: Attack) -> None:
    """Joins the rig's sensor channel, never reads, floods echo requests; reconnects when cut."""
    while not stop.is_set():
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            s.settimeout(5)
            s.connect((HOST, port))
            _read_until(s, b"< hi >")
            s.sendall(b"< open sensor >< hilbridge 1 >< rawmode >")
            tally.connects += 1
            chunk = b"< echo >" * 1024
            while not stop.is_set():
                s.sendall(chunk)  # the hub reads these; their replies pile up for us
                tally.lines_sent += 1024
                time.sleep(0.01)  # pacing the attack, not synchronising anything
        except OSError:
            tally.dropped += 1
        finally:
            with contextlib.suppress(OSError):
                s.close()
        stop.wait(0.5)


def flood(port: int, rate: float, stop: threading.Event, tally: Attack) -> None:
    """Valid frames, echoes and one malformed command per batch, on its own channel."""
    period_s = 0.01
    per_batch = max(3, int(rate * period_s))
    frames = b"".join(b"< send %03X 8 %016X >" % (0x100 + i % 0x600, i) for i in range(per_batch - 2))
    batch = frames + b"< echo >< send 123 9 too long >"
    while not stop.is_set():
        try:
            s = _connect(port)
        except OSError:
            tally.dropped += 1
            stop.wait(0.5)
            continue
        try:
            _read_until(s, b"< hi >")
            s.sendall(b"< open flood >")
            _read_until(s, b"< ok >")
            s.setblocking(False)
            tally.connects += 1
            next_t = time.monotonic()
            while not stop.is_set():
                with contextlib.suppress(BlockingIOError):
                    while s.recv(1 << 16):  # take the replies; an empty read means closed
                        pass
                    raise ConnectionError("closed by the hub")
                try:
                    s.send(batch)
                    tally.lines_sent += per_batch
                except BlockingIOError:
                    pass
                next_t += period_s
                time.sleep(max(0.0, next_t - time.monotonic()))
        except OSError:
            tally.dropped += 1
        finally:
            with contextlib.suppress(OSError):
                s.close()


def idle_connections(port: int, n: int, stop: threading.Event, tally: Attack) -> None:
    """Keeps ``n`` connections open that never open a channel; replaces each one the hub closes."""
    sel = selectors.DefaultSelector()
    live: set[socket.socket] = set()

    def open_one() -> None:
        try:
            s = _connect(port, timeout_s=2.0)
        except OSError as exc:
            if len(tally.notes) < 5:
                tally.notes.append(f"connect failed: {exc}")
            return
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ)
        live.add(s)
        tally.connects += 1

    while not stop.is_set():
        while len(live) < n and not stop.is_set():
            open_one()
        for key, _ in sel.select(timeout=0.5):
            s = key.fileobj
            assert isinstance(s, socket.socket)
            try:
                data = s.recv(4096)  # the greeting, the idle-timeout error, or the end
            except OSError:
                data = b""
            if not data:
                sel.unregister(s)
                live.discard(s)
                s.close()
                tally.dropped += 1
    for s in live:
        s.close()


def rig_run(port: int, duration_s: float, boot_timeout_s: float, workdir: Path,
            index: int) -> dict[str, Any]:
    summary = workdir / f"run{index}.json"
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "bridge.cli", "run", "linear-groove", "--transport", "hub",
         "--hub", f"{HOST}:{port}", "--duration", str(duration_s), "--quiet",
         "--set", f"run.boot_timeout_s={boot_timeout_s:g}", "--summary", str(summary)],
        capture_output=True, text=True, cwd=REPO,
        env={k: v for k, v in os.environ.items() if k != "HILBRIDGE_HUB_TOKEN"},
    )
    out: dict[str, Any] = {"index": index, "exit": proc.returncode,
                           "wall_s": round(time.perf_counter() - t0, 1),
                           "load_avg_1min": round(os.getloadavg()[0], 1)}
    if proc.returncode == 0:
        s = json.loads(summary.read_text())
        out.update(profile=s["profile_sha256"], logs=s["logs_sha256"])
    else:
        out["stderr"] = proc.stderr[-1500:]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--rig-duration", type=float, default=0.2, metavar="S", help="simulated seconds per rig run")
    p.add_argument("--idle", type=int, default=500, help="idle connections")
    p.add_argument("--flood-rate", type=float, default=20_000, help="lines per second from the flood client")
    p.add_argument("--boot-timeout", type=float, default=300.0, metavar="S",
                   help="run.boot_timeout_s of every rig run, clean or not: node processes start "
                        "slowly on a loaded machine, and the first run may compile the kernels")
    p.add_argument("--json", type=Path, help="write the results here")
    args = p.parse_args(argv)

    work = Path(tempfile.mkdtemp(prefix="hilbridge-soak-"))
    hub_log = (work / "hub.stderr").open("w+")
    hub = subprocess.Popen([sys.executable, "-m", "bridge.cli", "hub", "--host", HOST, "--port", "0"],
                           stdout=subprocess.PIPE, stderr=hub_log, text=True, cwd=REPO)
    assert hub.stdout is not None
    first = hub.stdout.readline().strip()
    port = int(first.rsplit(":", 1)[1])
    print(f"soak: hub pid {hub.pid} at {first[5:]}; work dir {work}", flush=True)

    result: dict[str, Any] = {"minutes": args.minutes, "rig_duration_s": args.rig_duration,
                              "idle_connections": args.idle, "flood_rate": args.flood_rate,
                              "host": platform.node(), "cpus": os.cpu_count(),
                              "python": platform.python_version()}
    stop = threading.Event()
    samples: list[tuple[float, float]] = []
    try:
        clean = rig_run(port, args.rig_duration, args.boot_timeout, work, 0)
        if clean["exit"] != 0:
            print(clean.get("stderr", ""), file=sys.stderr)
            raise SystemExit("soak: the clean run failed")
        result["reference"] = {"profile": clean["profile"], "logs": clean["logs"],
                               "wall_s": clean["wall_s"]}
        rss_clean = _rss_mib(hub.pid)
        cpu0 = _cpu_s(hub.pid)
        print(f"soak: clean run {clean['wall_s']} s, profile {clean['profile'][:16]}…, hub RSS "
              f"{rss_clean:.1f} MiB", flush=True)

        attacks = {"never_reads": Attack("never_reads"), "flood": Attack("flood"),
                   "idle": Attack("idle")}
        threads = [
            threading.Thread(target=never_reads, args=(port, stop, attacks["never_reads"]), daemon=True),
            threading.Thread(target=flood, args=(port, args.flood_rate, stop, attacks["flood"]), daemon=True),
            threading.Thread(target=idle_connections, args=(port, args.idle, stop, attacks["idle"]), daemon=True),
        ]
        for t in threads:
            t.start()
        t_start = time.monotonic()
        t_end = t_start + args.minutes * 60

        def sample() -> None:
            while not stop.is_set():
                with contextlib.suppress(OSError, RuntimeError):
                    samples.append((time.monotonic() - t_start, _rss_mib(hub.pid)))
                stop.wait(1.0)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        runs: list[dict[str, Any]] = []
        while time.monotonic() < t_end:
            run = rig_run(port, args.rig_duration, args.boot_timeout, work, len(runs) + 1)
            run["t_s"] = round(time.monotonic() - t_start, 1)
            same = run.get("profile") == clean["profile"] and run.get("logs") == clean["logs"]
            run["identical"] = same
            runs.append(run)
            print(f"soak: run {run['index']} at {run['t_s']} s: exit {run['exit']}, "
                  f"{'identical' if same else 'DIFFERENT'}, {run['wall_s']} s; hub RSS "
                  f"{samples[-1][1] if samples else float('nan'):.1f} MiB", flush=True)
        elapsed = time.monotonic() - t_start
        stop.set()
        for t in threads:
            t.join(10)
        sampler.join(5)
        cpu = _cpu_s(hub.pid) - cpu0
    finally:
        stop.set()
        hub.terminate()
        with contextlib.suppress(subprocess.TimeoutExpired):
            hub.wait(10)
        if hub.poll() is None:
            hub.kill()
    hub_log.seek(0)
    log_text = hub_log.read()
    levels = {lvl: log_text.count(f" {lvl} ") for lvl in ("DEBUG", "INFO", "WARNING", "ERROR")}
    thirds = [[r for t, r in samples if k * elapsed / 3 <= t < (k + 1) * elapsed / 3] for k in range(3)]
    peak_thirds = [round(max(x), 1) if x else None for x in thirds]
    bounded = bool(samples) and None not in peak_thirds and \
        peak_thirds[2] <= peak_thirds[0] + _RSS_MARGIN_MIB  # type: ignore[operator]
    result.update({
        "elapsed_s": round(elapsed, 1),
        "runs": len(runs),
        "runs_identical": sum(r["identical"] for r in runs),
        "runs_failed": sum(r["exit"] != 0 for r in runs),
        "rig_wall_s_mean": round(sum(r["wall_s"] for r in runs) / max(1, len(runs)), 1),
        "load_avg_1min_range": [min(r["load_avg_1min"] for r in runs),
                                max(r["load_avg_1min"] for r in runs)] if runs else None,
        "hub_rss_mib": {"clean_run": round(rss_clean, 1),
                        "start": round(samples[0][1], 1) if samples else None,
                        "peak": round(max(r for _, r in samples), 1) if samples else None,
                        "end": round(samples[-1][1], 1) if samples else None,
                        "peak_per_third": peak_thirds, "bounded": bounded,
                        "peak_per_minute": [round(max(r for t, r in samples if m * 60 <= t < (m + 1) * 60), 1)
                                            for m in range(int(elapsed // 60) + 1)
                                            if any(m * 60 <= t < (m + 1) * 60 for t, _ in samples)]},
        "hub_cpu_s": round(cpu, 1),
        "attacks": {k: {**vars(a), "lines_per_s": round(a.lines_sent / elapsed)}
                    for k, a in attacks.items()},
        "hub_log_lines": levels,
        "hub_log_bytes": len(log_text),
        "hub_tracebacks": log_text.count("Traceback"),
        "run_details": runs,
    })
    text = json.dumps(result, indent=2)
    print(text)
    if args.json is not None:
        args.json.write_text(text + "\n")
    ok = (runs and result["runs_identical"] == len(runs) and bounded and not result["hub_tracebacks"])
    print(f"soak: {'PASS' if ok else 'FAIL'}: {result['runs_identical']}/{len(runs)} runs identical, "
          f"hub RSS peak per third {peak_thirds} MiB, {result['hub_tracebacks']} tracebacks", flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
