"""Run an experiment from Python, use its logs as numpy arrays, and read its recording back.

    python examples/run_from_python.py                 # 2 s of the linear groove (~10 s)
    python examples/run_from_python.py --duration 0.5 --out /tmp/run

docs/python-api.md explains each call. tests/test_examples.py runs this script (so CI does).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from bridge import Compensation, load_recording, run_experiment


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=2.0, help="simulated seconds (default 2)")
    ap.add_argument("--out", type=Path, default=None, help="keep the recording and report here")
    args = ap.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="hilbridge-example-"))

    # One run of the thesis's linear groove with predicted-deflection compensation, the DAQ
    # sampling at the PMAC's 752 Hz instead of 10 kHz, on python-can's virtual bus (one process).
    run = run_experiment("linear-groove", compensation=Compensation.DEFLECTION, transport="virtual",
                         duration_s=args.duration, seed=1, settings={"daq.sample_hz": 752},
                         record=out / "run.mcap", report_dir=out / "report")
    s = run.summary
    print(f"max |profile error| {s['max_abs_error_um']:.2f} µm, rms {s['rms_error_um']:.2f} µm "
          f"(seed {s['seed']}, {s['transport']}, daq.sample_hz = {s['settings']['set']['daq.sample_hz']:g})")

    # The logs are numpy arrays: the PMAC's loop log, one row per motion-program tick.
    pmac = run.logs["pmac"]
    dt_s = np.diff(pmac["loop_t_s"])
    print(f"PMAC loop: {1.0 / float(np.median(dt_s)):.1f} Hz over {pmac['loop_t_s'].size} ticks; "
          f"peak F_z read {float(np.max(pmac['fz_n'])):.2f} N")

    # The recording holds every frame, signal and log: read it back without rerunning.
    rec = load_recording(out / "run.mcap")
    same = all(np.array_equal(rec.require_run().logs["pmac"][k], pmac[k]) for k in pmac)
    print(f"recording {rec.path.name}: {rec.status}, logs bit-identical: {same}, "
          f"profile {rec.summary['profile_sha256'][:12] if rec.summary else '?'}")
    print(f"report: {run.report}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
