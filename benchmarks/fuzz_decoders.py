"""Decode thousands of corrupted log files of every format; count the tracebacks (there must be none).

    python benchmarks/fuzz_decoders.py                   # 1,000 files per format, seed 0
    python benchmarks/fuzz_decoders.py -n 5000 --seed 3 --format blf --format candump

For each format ``hilbridge decode`` reads (MCAP, BLF compressed and not, ASC, candump
-L / default / -ta) a valid file of synthetic thesis traffic is damaged by seeded
mutations (tests/_fuzz.py: bit flips, truncation, length fields set to extremes, spans
repeated, deleted, swapped; line and digit edits for the text formats) and decoded
completely. Each file is either decoded (possibly with a warning: an MCAP cut short
gives the frames before the damage), refused with one clear error (HilbridgeError), or
ends in a traceback: a bug. The table gives the counts, the slowest file and the most
common refusals; tracebacks are printed with the damaged files kept for reproduction.
Exit status 1 if any file gave a traceback. CPU seconds are printed beside wall time.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
for p in (REPO, REPO / "tests"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from _fuzz_decoders import FORMATS, fuzz_format  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-n", type=int, default=1000, help="damaged files per format (default 1000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--format", action="append", choices=sorted(FORMATS), help="only these formats (repeatable)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the damaged files that failed here")
    args = ap.parse_args()
    formats = args.format or list(FORMATS)
    failed = 0
    with tempfile.TemporaryDirectory(prefix="hilbridge-fuzz-") as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        print(f"{'format':18s} {'files':>6s} {'decoded':>8s} {'warned':>7s} {'refused':>8s} {'tracebacks':>10s} "
              f"{'slowest':>9s} {'wall':>7s} {'cpu':>7s}")
        for fmt in formats:
            t0, c0 = time.perf_counter(), time.process_time()
            c = fuzz_format(fmt, args.n, work, seed=args.seed)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            print(f"{fmt:18s} {c.files:6d} {c.decoded:8d} {c.warned:7d} {c.refused:8d} {c.tracebacks:10d} "
                  f"{c.slowest_s * 1e3:7.1f}ms {wall:6.1f}s {cpu:6.1f}s", flush=True)
            top = sorted(c.messages.items(), key=lambda kv: -kv[1])[:3]
            for text, k in top:
                print(f"    {k:5d} x {text}")
            for f in c.failures:
                print(f"  TRACEBACK {f}")
            failed += c.tracebacks
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
