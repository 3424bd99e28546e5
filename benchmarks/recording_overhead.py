"""What ``--record`` costs: the same run with and without a recording, in one invocation.

    python benchmarks/recording_overhead.py                       # linear-groove, 3 s, virtual
    python benchmarks/recording_overhead.py --duration 12.3 --repeat 2
    python benchmarks/recording_overhead.py --transport hub --duration 2 --writer process

Each round runs the experiment without recording and with each RunRecorder writer
(``process``: a child process; ``thread``: a thread), in alternating order, and times what
``run_experiment`` does (rig, run, summary, and for a recorded run the recorder's start,
writing the logs and closing the file) and its CPU time (all threads, plus finished child processes). It
prints every pair, then the best (least disturbed) and the median of each, their ratio
(recorded / plain − 1 = the overhead) and the file size.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bridge.experiments.registry import (  # noqa: E402
    EXPERIMENTS,
    experiment_rig,
    load_recording,
)
from bridge.recording.recorder import RunRecorder  # noqa: E402
from bridge.rig.orchestrate import run_rig  # noqa: E402
from bridge.transports.busmap import Transport  # noqa: E402


def cpu_s() -> float:
    """CPU time of this process (every thread) and of its finished children (node and writer processes)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def timed(args: argparse.Namespace, record: Path | None, writer: str) -> tuple[float, float, dict[str, object]]:
    """(wall s, CPU s, summary) of one run: what run_experiment does, with the writer chosen."""
    c0, t0 = cpu_s(), time.perf_counter()
    rig = experiment_rig(args.experiment, compensation=args.compensation, duration_s=args.duration)
    recorder = RunRecorder(record, rig, experiment=args.experiment, writer=writer) if record else None
    out = run_rig(rig, Transport(args.transport), on_frame=recorder.on_frame if recorder else None)
    summary = EXPERIMENTS[args.experiment].summary_of(rig, out)
    if recorder is not None:
        recorder.finish(out, summary)
    return time.perf_counter() - t0, cpu_s() - c0, summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--experiment", default="linear-groove")
    ap.add_argument("--compensation", default="deflection")
    ap.add_argument("--transport", default="virtual", choices=[t.value for t in Transport if t is not Transport.AUTO])
    ap.add_argument("--duration", type=float, default=3.0, help="simulated seconds per run (default 3)")
    ap.add_argument("--repeat", type=int, default=3, help="pairs of runs (default 3)")
    ap.add_argument("--writer", default="both", choices=["process", "thread", "both"],
                    help="RunRecorder writer to measure (default both, interleaved)")
    args = ap.parse_args(argv)
    modes = ["plain", *(["process", "thread"] if args.writer == "both" else [args.writer])]
    wall: dict[str, list[float]] = {m: [] for m in modes}
    cpu: dict[str, list[float]] = {m: [] for m in modes}
    with tempfile.TemporaryDirectory(prefix="hilbridge-bench-") as tmp:
        path = Path(tmp) / "run.mcap"
        timed(args, None, "thread")  # warm-up: imports, caches
        for i in range(args.repeat):
            order = modes if i % 2 == 0 else modes[::-1]
            for mode in order:
                w, c, summary = timed(args, path if mode != "plain" else None, mode)
                wall[mode].append(w)
                cpu[mode].append(c)
                print(f"round {i + 1}: {mode:8s} wall {w:7.3f} s  CPU {c:7.3f} s  (sim {summary['sim_time_s']:.3f} s)",
                      flush=True)
        size = path.stat().st_size
        result = load_recording(path).metadata["result"]
    frames = int(result["frames_recorded"])
    print()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.1f}, Python {platform.python_version()}")
    print(f"{args.experiment} --compensation {args.compensation} --transport {args.transport} "
          f"--duration {args.duration}: {frames} frames, {args.repeat} rounds")
    for mode in modes[1:]:
        for what, data in (("wall", wall), ("CPU ", cpu)):
            for stat, fn in (("best", min), ("median", statistics.median)):
                p, r = fn(data["plain"]), fn(data[mode])
                print(f"writer {mode:7s} {what} {stat:6s}: plain {p:7.3f} s, recorded {r:7.3f} s, ratio {r / p:.3f} "
                      f"(overhead {100 * (r / p - 1):+5.1f} %, {(r - p) / frames * 1e6:5.1f} µs per frame)")
    print(f"recording: {size / 1e6:.2f} MB ({size / frames:.0f} bytes per frame incl. signals, events and logs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
