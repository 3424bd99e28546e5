"""Where one in-process run of the rig spends its time: wall time per device and runtime step.

    python benchmarks/rig_profile.py                         # bus-free link, the 12.2 s linear groove
    python benchmarks/rig_profile.py --transport virtual --duration 4
    python benchmarks/rig_profile.py --kernels numpy                # the devices' numpy path

Wraps the hot methods with ``time.perf_counter`` (about 1 µs of overhead per wrapped call, so
the total is ~10 % above an unwrapped run) and prints, per method, seconds, calls, µs per call
and the share of the run's wall time. Nested rows (e.g. ``Machine._ticks`` inside
``Machine.advance``) are included in their parents. The baseline is the run's own wall time.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can.interfaces.virtual as virtual_bus

import bridge.runtime.node as node
import firmware_sim.cutting as cutting
import firmware_sim.daq as daq
import firmware_sim.machine as machine
import firmware_sim.pmac as pmac
from bridge.experiments.registry import experiment_rig
from bridge.rig.orchestrate import run_rig
from bridge.transports.busmap import Transport
from firmware_sim import kernels

HOT: tuple[tuple[Any, str, str], ...] = (
    (machine.Machine, "advance", "machine"),
    (machine.Machine, "_new_anchors", "  machine: slide anchors (servo changes)"),
    (machine.Machine, "_mean_force", "    revolution-mean force"),
    (machine.Machine, "_pass_times", "  machine: tooth-pass instants"),
    (machine.Machine, "_chunk_compiled", "  machine: compiled chunk (kernel + outputs, logs)"),
    (machine.Machine, "_ticks", "  machine: force waveform + load cell"),
    (machine.Machine, "_loadcell", "    load cell"),
    (machine.Machine, "_passes", "  machine: tooth passes (groove stamps)"),
    (cutting.CoupledCut, "lookup", "  machine: coupled-cut lookup"),
    (machine.Machine, "_stamp_one", "    groove stamp"),
    (pmac.Pmac, "advance", "pmac"),
    (pmac.Pmac, "_tick", "  pmac: motion-program loop body"),
    (daq.Daq, "advance", "daq"),
    (node.NodeRuntime, "sample", "input sampling (inside the devices)"),
    (node.NodeRuntime, "_flush", "frame packing + send"),
    (node.NodeRuntime, "receive", "frame delivery"),
    (virtual_bus.VirtualBus, "send", "  python-can virtual send"),
)


def instrument(acc: dict[str, float], calls: dict[str, int]) -> Callable[[], None]:
    """Wrap every HOT method; returns a function that restores them."""
    saved = []
    for cls, meth, label in HOT:
        orig = getattr(cls, meth)
        saved.append((cls, meth, orig))

        def timed(self: Any, *a: Any, _orig: Any = orig, _label: str = label, **k: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return _orig(self, *a, **k)
            finally:
                acc[_label] += time.perf_counter() - t0
                calls[_label] += 1

        setattr(cls, meth, timed)

    def restore() -> None:
        for cls, meth, orig in saved:
            setattr(cls, meth, orig)

    return restore


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--transport", choices=["direct", "virtual"], default="direct")
    ap.add_argument("--duration", type=float, default=12.3, help="simulated seconds (default: the whole program)")
    ap.add_argument("--kernels", choices=["numba", "numpy"], default=None,
                    help="the devices' path (default: compiled if numba is installed)")
    args = ap.parse_args()
    if args.kernels:
        kernels.select(args.kernels)
    transport = Transport(args.transport)
    run_rig(experiment_rig("linear-groove", compensation="deflection", duration_s=0.3), transport)  # warm-up
    acc: dict[str, float] = defaultdict(float)
    calls: dict[str, int] = defaultdict(int)
    restore = instrument(acc, calls)
    try:
        rig = experiment_rig("linear-groove", compensation="deflection", duration_s=args.duration)
        t0, c0 = time.perf_counter(), time.process_time()
        out = run_rig(rig, transport)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        restore()
    print(f"{args.transport}, kernels {'numba' if kernels.compiled() else 'numpy'}: "
          f"{out.sim_time_s:.2f} simulated s in {wall:.2f} s wall "
          f"({out.sim_time_s / wall:.2f}x real time, {cpu / out.sim_time_s:.3f} CPU s per simulated s, "
          "instrumented)")
    print(f"{'':44s} {'s':>7s} {'calls':>8s} {'us/call':>8s} {'share':>6s}")
    for _, _, label in HOT:
        if calls[label]:
            print(f"{label:44s} {acc[label]:7.3f} {calls[label]:8d} {acc[label] / calls[label] * 1e6:8.1f} "
                  f"{100 * acc[label] / wall:5.1f}%")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
