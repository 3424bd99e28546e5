"""Frames from another sender on the run's buses: the nodes count them, the summary reports
them, the run's result does not change, and the recording keeps every frame of the run.

The same frames go onto vcan0 with can-utils' ``cansend`` in tests/test_can_utils.py (CI VM);
here they come from a python-can client of the hub, on the host.
"""

from __future__ import annotations

import threading
from typing import Any

import can
import pytest

from bridge.experiments.registry import experiment_rig, load_recording
from bridge.experiments.run import run_experiment
from bridge.rig.specs import THESIS_DEVICES
from bridge.transports.busmap import Transport
from bridge.transports.hub import HubServer
from tests._foreign_frames import FOREIGN_FRAMES, expected_frame_errors

DURATION_S = 0.3  # in the groove after 0.1 s, so the run has a profile to compare
SEED = 3


def _inject_when_running(port: int, done: threading.Event, errors: list[str]) -> None:
    """Wait for the first force frame on the hub (the run is past its boot barrier), then send
    every foreign frame on its bus."""
    force_id = experiment_rig("linear-groove").harness.wire("force").can_id
    try:
        with can.Bus(interface="hilbridge", channel="sensor", host="127.0.0.1", port=port, fd=True) as sensor:
            while not done.is_set():
                msg = sensor.recv(0.5)
                if msg is not None and msg.arbitration_id == force_id:
                    break
            else:
                errors.append("the run ended before a force frame was seen")
                return
            for f in FOREIGN_FRAMES:
                if f.bus == "sensor":
                    sensor.send(f.message())
                else:
                    with can.Bus(interface="hilbridge", channel=f.bus, host="127.0.0.1", port=port) as other:
                        other.send(f.message())
    except Exception as exc:  # reported by the test, not lost in the thread
        errors.append(f"{type(exc).__name__}: {exc}")


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("foreign")
    clean = run_experiment("linear-groove", compensation="deflection", transport=Transport.VIRTUAL,
                           duration_s=DURATION_S, seed=SEED, show_progress=False)
    hub = HubServer(host="127.0.0.1", port=0)
    port = hub.start()
    done, errors = threading.Event(), []
    injector = threading.Thread(target=_inject_when_running, args=(port, done, errors), daemon=True)
    injector.start()
    path = tmp / "hub.mcap"
    try:
        dirty = run_experiment("linear-groove", compensation="deflection", transport=Transport.HUB,
                               duration_s=DURATION_S, seed=SEED, record=path, hub_address=("127.0.0.1", port),
                               show_progress=False)
    finally:
        done.set()
        injector.join(30)
        hub.stop()
    assert not errors, errors
    return {"clean": clean.summary, "dirty": dirty.summary, "path": path}


def test_the_summary_counts_what_each_node_could_not_use(runs: dict[str, Any]) -> None:
    harness = experiment_rig("linear-groove").harness
    want = expected_frame_errors(harness, THESIS_DEVICES, FOREIGN_FRAMES, one_channel=False)
    assert runs["dirty"]["frame_errors"] == want and sum(want.values()) > len(FOREIGN_FRAMES)
    assert runs["clean"]["frame_errors"] == dict.fromkeys(THESIS_DEVICES, 0)


def test_the_run_is_the_same_with_them(runs: dict[str, Any]) -> None:
    assert runs["dirty"]["profile_sha256"] == runs["clean"]["profile_sha256"]


def test_the_recording_keeps_every_frame_of_the_run(runs: dict[str, Any]) -> None:
    result = load_recording(runs["path"]).metadata["result"]
    unknown = sum(1 for f in FOREIGN_FRAMES if "does not have" in f.what or f.message().is_extended_id)
    assert int(result["unknown_frames"]) == unknown
    assert int(result["decode_errors"]) == len(FOREIGN_FRAMES) - unknown
    assert int(result["frames_recorded"]) == int(result["frames_sent"]) + len(FOREIGN_FRAMES)
    assert result["frames_missing"] == "0"
