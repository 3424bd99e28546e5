"""Run recordings across processes: the orchestrator's listener on the hub (bridge.recording.recorder)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from bridge.experiments.registry import load_recording
from bridge.experiments.run import run_experiment
from bridge.recording.mcap_io import McapReader
from bridge.transports.busmap import Transport
from tests._recording_wait import wait_for_frames

REPO = Path(__file__).resolve().parents[1]


def _signals(path: Path) -> list[tuple[str, int, dict[str, Any]]]:
    """(topic, virtual time = log time − the file's time origin, payload), sorted."""
    origin = int(load_recording(path).metadata["run"]["time_origin_ns"])
    with path.open("rb") as f:
        out = [(ch.topic, m.log_time - origin, json.loads(m.data)) for _, ch, m in make_reader(f).iter_messages(
            log_time_order=False) if ch.topic.startswith("/signals/")]
    return sorted(out, key=lambda m: (m[0], m[1]))


def test_hub_recording_matches_virtual(tmp_path: Path) -> None:
    """Across processes the listener records exactly the signals the in-process run records."""
    runs = {}
    for transport in (Transport.VIRTUAL, Transport.HUB):
        path = tmp_path / f"{transport.value}.mcap"
        s = run_experiment("linear-groove", compensation="deflection", transport=transport, duration_s=0.3, seed=3,
                           record=path).summary
        runs[transport] = (path, s)
    (vpath, vs), (hpath, hs) = runs[Transport.VIRTUAL], runs[Transport.HUB]
    assert hs["profile_sha256"] == vs["profile_sha256"]
    result = load_recording(hpath).metadata["result"]
    assert result["frames_missing"] == "0" and result["transport"] == "hub"
    assert int(result["frames_recorded"]) == int(result["frames_sent"]) > 1000
    assert _signals(hpath) == _signals(vpath)


def test_interrupted_hub_run_closes_its_file(tmp_path: Path) -> None:
    path = tmp_path / "hub-int.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "bridge.cli", "run", "linear-groove", "--transport", "hub",
                             "--record", str(path), "--quiet"], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        wait_for_frames(path, proc)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err.decode()
    frames = list(McapReader(path))
    r = load_recording(path)
    assert r.complete and r.status == "interrupted" and r.run is None
    assert int(r.metadata["result"]["frames_recorded"]) == len(frames) > 0
