"""The hashes of one run, array by array: to find what differs between two machines.

    python tools/run_hashes.py -o here.json                 # on each machine (or installation)
    python tools/run_hashes.py --compare here.json there.json

The first runs linear-groove (deflection compensation, seed 3, 0.25 s of simulated time, one
process) and writes the summary's ``profile_sha256`` and ``logs_sha256`` with a SHA-256 per
logged array and the versions of Python, numpy and scipy and numpy's SIMD level. The second
says which hashes and arrays differ. docs/architecture.md ("What the hashes cover") has what
was measured with it.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import json
import platform
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import scipy  # noqa: E402

from bridge.analysis.groove import summarize  # noqa: E402
from bridge.experiments.registry import EXPERIMENTS, experiment_rig  # noqa: E402
from bridge.rig.orchestrate import run_rig  # noqa: E402
from bridge.transports.busmap import Transport  # noqa: E402

#: SIMD features that choose numpy's float64 kernels (numpy 2 groups them as X86_V2/V3/V4).
_SIMD = ("SSE42", "AVX", "AVX2", "FMA3", "AVX512F", "AVX512_SKX", "X86_V2", "X86_V3", "X86_V4")


def _simd() -> list[str]:
    """The features of _SIMD numpy found and uses on this machine."""
    features: dict[str, bool] = {}
    for module in ("numpy._core._multiarray_umath", "numpy.core._multiarray_umath"):  # numpy 2.x, 1.x
        try:
            features = importlib.import_module(module).__cpu_features__
            break
        except (ImportError, AttributeError):
            continue
    return [k for k in _SIMD if features.get(k)]


def measure(duration_s: float = 0.25) -> dict[str, Any]:
    rig = experiment_rig("linear-groove", compensation="deflection", duration_s=duration_s, seed=3)
    out = run_rig(rig, Transport.VIRTUAL)
    s = summarize(EXPERIMENTS["linear-groove"], rig, out)
    arrays = {f"{node}/{key}": hashlib.sha256(np.ascontiguousarray(v, dtype=np.float64).tobytes()).hexdigest()
              for node, logs in sorted(out.logs.items()) for key, v in sorted(logs.items())}
    return {"python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
            "machine": platform.machine(), "simd": _simd(), "duration_s": duration_s,
            "profile_sha256": s["profile_sha256"], "logs_sha256": s["logs_sha256"], "arrays": arrays}


def compare(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    lines = [f"{k}: {a.get(k)} / {b.get(k)}" for k in ("python", "numpy", "scipy", "machine", "simd")]
    for k in ("profile_sha256", "logs_sha256"):
        lines.append(f"{k}: {'same' if a[k] == b[k] else 'DIFFERS'}")
    differ = sorted(k for k in set(a["arrays"]) | set(b["arrays"]) if a["arrays"].get(k) != b["arrays"].get(k))
    lines.append(f"arrays that differ: {len(differ)} of {len(a['arrays'])}" + (": " + ", ".join(differ) if differ else ""))
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-o", "--output", type=Path, help="write the hashes here (default: standard output)")
    ap.add_argument("--duration", type=float, default=0.25, metavar="SECONDS", help="simulated time of the run")
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("A.json", "B.json"), help="compare two outputs")
    args = ap.parse_args(argv)
    if args.compare:
        try:
            a, b = (json.loads(p.read_text()) for p in args.compare)
        except (OSError, ValueError) as exc:
            print(f"cannot read the hashes: {exc}", file=sys.stderr)
            return 2
        print("\n".join(compare(a, b)))
        return 0 if a["logs_sha256"] == b["logs_sha256"] and a["profile_sha256"] == b["profile_sha256"] else 1
    text = json.dumps(measure(args.duration), indent=1)
    if args.output:
        args.output.write_text(text + "\n")
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
