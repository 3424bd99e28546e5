"""Many hub runs with ``--record``: does any recording miss a frame the nodes sent?

    python benchmarks/soak_recording.py                          # 50 runs of 0.2 s, linear-groove, hub
    python benchmarks/soak_recording.py --runs 100 --duration 1 --transport socketcan

Each run is ``hilbridge run EXPERIMENT --transport hub --record run.mcap --duration D --seed k``
(k = 1..N, one process per node, the recording listener in this process). After each run
the recording's result record is read: frames the nodes sent, frames of the run recorded,
frames missing; and every node's last heartbeat on each of its buses must be its final one
(state STOPPED or FAULT) — the frame that went missing before the hub client closed its
connection gracefully (a node's process exits right after sending it). Prints one line
per run and the totals; exit status 1 if any frame was missing.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bridge.experiments.registry import EXPERIMENTS, experiment_rig  # noqa: E402
from bridge.experiments.run import run_experiment  # noqa: E402
from bridge.recording.mcap_io import McapReader, read_metadata  # noqa: E402
from bridge.transports.busmap import Transport  # noqa: E402
from protocols.frames import EventCodec, Heartbeat, NodeState  # noqa: E402
from protocols.wires import EventKind  # noqa: E402


def final_heartbeats_missing(path: Path, experiment: str) -> list[str]:
    """Nodes (and buses) whose last recorded heartbeat is not a final one (STOPPED/FAULT)."""
    harness = experiment_rig(experiment).harness
    beats = {(e.bus, e.can_id): e for e in harness.events if e.kind is EventKind.HEARTBEAT}
    last: dict[str, NodeState] = {}
    for msg in McapReader(path):
        e = beats.get((str(msg.channel), msg.arbitration_id))
        if e is not None:
            hb = EventCodec(e).decode(msg.data)
            assert isinstance(hb, Heartbeat)
            last[f"{e.producer} on {e.bus}"] = hb.state
    # a node's final heartbeat goes out as heartbeat_<node> (the others only announce it at boot)
    want = {f"{e.producer} on {e.bus}" for e in beats.values() if e.name == f"heartbeat_{e.producer}"}
    return sorted(k for k in want if last.get(k) not in (NodeState.STOPPED, NodeState.FAULT))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--duration", type=float, default=0.2, help="simulated seconds per run (default 0.2)")
    ap.add_argument("--experiment", default="linear-groove", choices=sorted(EXPERIMENTS))
    ap.add_argument("--transport", default="hub", choices=["hub", "socketcan"])
    ap.add_argument("--keep", type=Path, default=None, help="keep the recordings here")
    args = ap.parse_args()
    missing_runs = 0
    frames = missing = 0
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="hilbridge-soak-") as tmp:
        out_dir = args.keep or Path(tmp)
        out_dir.mkdir(parents=True, exist_ok=True)
        for k in range(1, args.runs + 1):
            path = out_dir / f"run-{k:03d}.mcap"
            t0 = time.perf_counter()
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                run_experiment(args.experiment, transport=Transport(args.transport), duration_s=args.duration,
                               seed=k, record=path, show_progress=False)
            result = read_metadata(path)["result"]
            sent, lost = int(result["frames_sent"]), int(result["frames_missing"])
            finals = final_heartbeats_missing(path, args.experiment)
            said = [str(w.message) for w in caught if "missing" in str(w.message)]
            bad = bool(lost or finals or said)
            missing_runs += bad
            frames += sent
            missing += lost
            print(f"run {k:3d}: {sent:6d} frames sent, {sent - lost:6d} recorded, {lost} missing, final heartbeats {'all there' if not finals else 'MISSING: ' + ', '.join(finals)}"
                  f"{' ' + '; '.join(said) if said else ''}  ({time.perf_counter() - t0:.1f} s)", flush=True)
    print(f"{args.runs} runs ({args.experiment}, {args.transport}, {args.duration:g} s each): {frames} frames sent, "
          f"{missing} missing, {missing_runs} runs with a frame missing; {time.perf_counter() - t_start:.0f} s wall")
    return 1 if missing_runs else 0


if __name__ == "__main__":
    sys.exit(main())
