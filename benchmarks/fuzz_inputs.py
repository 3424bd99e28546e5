"""Long fuzz runs of the line protocols and the config: SLCAN, the PMAC host link, rig TOML / --set.

    python benchmarks/fuzz_inputs.py                   # 20,000 inputs per target, seed 0
    python benchmarks/fuzz_inputs.py -n 100000 --seed 4 --target slcan

The loops of tests/_fuzz_inputs.py (run with a few thousand inputs in the suite): damaged
variants of valid command lines, frame lines, host-link byte chunks and rig configs
(tests/_fuzz.py). Each input is taken or refused the documented way (BEL, <BELL>ERRnnn,
a HilbridgeError) or is a traceback: a bug. Prints the counts per target with wall and
CPU time; exit status 1 if any input gave a traceback.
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

from _fuzz_inputs import fuzz_config, fuzz_host_link, fuzz_slcan, fuzz_slcan_frames  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-n", type=int, default=20_000, help="inputs per target (default 20,000)")
    ap.add_argument("--seed", type=int, default=0)
    targets = ("slcan", "slcan-frames", "host-link", "config")
    ap.add_argument("--target", action="append", choices=targets, help="only these (repeatable)")
    args = ap.parse_args()
    failed = 0
    print(f"{'target':14s} {'inputs':>8s} {'accepted':>9s} {'refused':>8s} {'tracebacks':>10s} {'wall':>7s} {'cpu':>7s}")
    with tempfile.TemporaryDirectory(prefix="hilbridge-fuzz-") as tmp:
        for name in args.target or targets:
            t0, c0 = time.perf_counter(), time.process_time()
            if name == "slcan":
                c = fuzz_slcan(args.n, args.seed)
            elif name == "slcan-frames":
                c = fuzz_slcan_frames(args.n, args.seed)
            elif name == "host-link":
                c = fuzz_host_link(args.n, args.seed)
            else:
                c = fuzz_config(args.n, Path(tmp), args.seed)
            print(f"{name:14s} {c.inputs:8d} {c.accepted:9d} {c.refused:8d} {c.tracebacks:10d} "
                  f"{time.perf_counter() - t0:6.1f}s {time.process_time() - c0:6.1f}s", flush=True)
            for f in c.failures:
                print(f"  TRACEBACK {f}")
            failed += c.tracebacks
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
