"""Long fuzz runs of the hub protocol: 100,000 mutated commands and more, 0 tracebacks expected.

    python benchmarks/fuzz.py hub                           # 100,000 inputs, seed 1
    python benchmarks/fuzz.py hub --inputs 200000 --seeds 1 2 3 --json fuzz-hub.json

The fuzzer is the suite's (tests/_hub_fuzz.py, which says what is checked); here it runs long,
against a hub in this process, with every log record of the process watched. Reported per seed
and in total: inputs, bytes and commands sent, error and ok replies, frames forwarded, markers
checked, findings (frames lost, reordered, or differing from what the codec accepts), log
records at ERROR, tracebacks (records with exception info, and exceptions in any thread), the
hub's disconnects, wall and CPU seconds, and the process's peak resident memory. Exit status 1
if anything was found.
"""

from __future__ import annotations

import argparse
import json
import logging
import resource
import sys
import threading
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bridge.transports.hub import HubServer  # noqa: E402
from tests._hub_fuzz import run_hub_fuzz  # noqa: E402


class _Watch(logging.Handler):
    """Counts what must not happen: ERROR records and tracebacks, from any logger or thread."""

    def __init__(self) -> None:
        super().__init__(level=logging.DEBUG)
        self.errors: list[str] = []
        self.tracebacks = 0

    def emit(self, record: logging.LogRecord) -> None:
        if record.exc_info:
            self.tracebacks += 1
        if record.levelno >= logging.ERROR or record.exc_info:
            self.errors.append(f"{record.name}: {record.getMessage()}"[:300])


def fuzz_hub(inputs: int, seed: int, batch: int, watch: _Watch) -> dict[str, Any]:
    t0, c0 = time.perf_counter(), time.process_time()
    with HubServer(port=0, max_bad_lines=10**9) as hub:
        counts = run_hub_fuzz(hub.port, inputs, seed=seed, batch=batch)
        disconnects = hub.disconnect_count
    return {
        "seed": seed,
        "inputs": counts.inputs,
        "bytes_sent": counts.bytes_sent,
        "commands": counts.commands,
        "error_replies": counts.error_replies,
        "ok_replies": counts.ok_replies,
        "frames_forwarded": counts.frames_forwarded,
        "markers_checked": counts.markers_checked,
        "findings": counts.findings[:20],
        "findings_count": len(counts.findings),
        "hub_disconnects": disconnects,
        "wall_s": round(time.perf_counter() - t0, 2),
        "cpu_s": round(time.process_time() - c0, 2),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("target", choices=["hub"], help="what to fuzz")
    p.add_argument("--inputs", type=int, default=100_000, help="mutated commands per seed")
    p.add_argument("--seeds", type=int, nargs="+", default=[1])
    p.add_argument("--batch", type=int, default=50, help="mutants per write")
    p.add_argument("--json", type=Path, help="write the results here")
    args = p.parse_args(argv)

    watch = _Watch()
    root = logging.getLogger()
    root.addHandler(watch)
    root.setLevel(logging.INFO)  # the hub's per-command lines too (rate limited), to count them
    thread_errors: list[str] = []
    threading.excepthook = lambda a: thread_errors.append(f"{a.exc_type.__name__}: {a.exc_value}")

    runs = []
    for seed in args.seeds:
        run = fuzz_hub(args.inputs, seed, args.batch, watch)
        runs.append(run)
        print(f"hub seed {seed}: {run['inputs']} inputs, {run['commands']} commands, "
              f"{run['error_replies']} error replies, {run['frames_forwarded']} frames forwarded, "
              f"{run['findings_count']} findings, {run['wall_s']} s wall, {run['cpu_s']} s CPU",
              flush=True)
    total = {
        "target": args.target,
        "inputs": sum(r["inputs"] for r in runs),
        "commands": sum(r["commands"] for r in runs),
        "error_replies": sum(r["error_replies"] for r in runs),
        "frames_forwarded": sum(r["frames_forwarded"] for r in runs),
        "findings": sum(r["findings_count"] for r in runs),
        "error_records": len(watch.errors),
        "tracebacks": watch.tracebacks + len(thread_errors),
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "python": sys.version.split()[0],
        "runs": runs,
        "first_errors": (watch.errors + thread_errors)[:10],
    }
    text = json.dumps(total, indent=2)
    print(text)
    if args.json is not None:
        args.json.write_text(text + "\n")
    return 1 if total["findings"] or total["error_records"] or total["tracebacks"] else 0


if __name__ == "__main__":
    sys.exit(main())
