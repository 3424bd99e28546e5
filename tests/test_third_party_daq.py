"""A third-party device in the loop: a DAQ stand-in written with python-can + cantools + the DBC only.

tests/third_party/daq_standin.py (its own process, no import of protocols/firmware_sim/bridge)
plays the DAQ against the emulated PMAC and machine in real time, once on the hub (interface
``hilbridge``) and once through the emulated SLCAN adapter with python-can's stock ``slcan``
interface. The rig config marks the DAQ ``external``, so the orchestrator does not start it and
runs the emulated rest co-located (PMAC and machine in one process on in-process buses, only
the DAQ's wires on the hub: bridge/runtime/colocated.py); the PMAC's logs must show the
predictions the stand-in sent, and the run must end without a fault.
"""

from __future__ import annotations

import ast
import contextlib
import json
import os
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from bridge.experiments.registry import experiment_rig
from bridge.rig.config import Rig
from bridge.rig.hardware import parse_hardware
from bridge.rig.orchestrate import run_rig
from bridge.runtime.realtime import RealtimeOptions
from bridge.runtime.results import RunOutput
from bridge.transports.busmap import Transport
from bridge.transports.hub import HubServer
from protocols.dbc import generate_dbc

STANDIN = Path(__file__).resolve().parent / "third_party" / "daq_standin.py"
EXTERNAL_DAQ = parse_hardware({"daq": "external"})


def test_the_standin_imports_nothing_of_the_project() -> None:
    tree = ast.parse(STANDIN.read_text())
    modules = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    modules |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert not modules & {"protocols", "firmware_sim", "bridge", "tests"}
    assert {"can", "cantools"} <= modules


def _run(rig: Rig, hub_port: int, sensor: str, control: str, tmp_path: Path) -> tuple[RunOutput, dict]:
    dbc = tmp_path / "rig.dbc"
    dbc.write_text(generate_dbc(rig.harness))  # what `hilbridge dbc` publishes for this rig
    out_json = tmp_path / "standin.json"
    standin = subprocess.Popen([sys.executable, str(STANDIN), "--dbc", str(dbc), "--sensor", sensor,
                                "--control", control, "--out", str(out_json), "--duration-s", "120"],
                               stdout=subprocess.PIPE, stderr=(tmp_path / "standin.stderr").open("w"), text=True)
    # A real DAQ has a processor of its own; on a shared test machine the stand-in gets the next
    # best thing where permitted, a real-time priority below the rig's (bridge.runtime.os_rt).
    with contextlib.suppress(PermissionError, AttributeError):
        os.sched_setscheduler(standin.pid, os.SCHED_FIFO, os.sched_param(30))
    try:
        assert standin.stdout is not None
        line = standin.stdout.readline()  # it is on the bus: its buses are open
        assert line.strip() == "ready", (tmp_path / "standin.stderr").read_text()
        # what crosses the hub: a listener on the sensor channel sees every frame sent there
        spy = can.Bus(interface="hilbridge", channel="sensor", port=hub_port, fd=True)
        try:
            out = run_rig(rig, Transport.HUB, hub_address=("127.0.0.1", hub_port), hardware=EXTERNAL_DAQ,
                          realtime=RealtimeOptions(heartbeat_misses=10), workdir=tmp_path / "run")
            seen = set()
            msg = spy.recv(0.5)
            while msg is not None:
                seen.add(msg.arbitration_id)
                msg = spy.recv(0.0)
        finally:
            spy.shutdown()
        out.info["sensor_ids_on_the_hub"] = seen
        assert standin.wait(60) == 0, (tmp_path / "standin.stderr").read_text()
    finally:
        if standin.poll() is None:
            standin.kill()
    return out, json.loads(out_json.read_text())


def _check(out: RunOutput, stats: dict, rig: Rig, run_dir: Path) -> None:
    assert "daq" not in out.logs  # external: not started by the orchestrator
    # the emulated rest ran co-located: one process, the PMAC-machine wires never on the hub
    assert (run_dir / "pmac+machine.stderr").exists() and not (run_dir / "pmac.stderr").exists()
    assert "co-located" in (run_dir / "pmac+machine.stderr").read_text()
    on_hub = out.info["sensor_ids_on_the_hub"]
    assert rig.harness.wire("encoder").can_id not in on_hub  # machine -> pmac only: in-process
    assert {rig.harness.wire("force").can_id, rig.harness.wire("daq_out").can_id} <= on_hub  # to / from the DAQ
    assert out.faults() == []  # it held real time: no heartbeat lost, no following error
    for node in ("pmac", "machine"):
        os_ = out.stats[node]["realtime"]["os"]
        assert os_ is not None and os_["gc"]  # what the process got of SCHED_FIFO etc. is reported
    assert stats["stop"] in ("STOP", "ABORT", "pmac STOPPED", "pmac FAULT")  # it heard the run end
    assert stats["force_frames"] > 100 and stats["daq_out_frames"] == stats["force_frames"]
    link = out.stats["pmac"]["realtime"]["links"]["daq_out"]
    assert link["frames"] > 100 and link["lost_frames"] == 0 and link["out_of_order_frames"] == 0
    pmac = out.logs["pmac"]
    got = pmac["daq_value_um"]  # what the PMAC's ACC-28A read on the daq_out pin, µm
    assert got.max() > 0.5  # the cut had begun: a real deflection estimate arrived
    # the PMAC read what the stand-in sent: its largest value, up to one 16-bit count (3 nm),
    # or less where the PMAC's 2273 Hz A/D missed the frames of the very largest one
    assert got.max() <= stats["max_prediction_um"] + 0.0031
    assert got.max() >= 0.8 * stats["max_prediction_um"]
    # and it is the stand-in's estimate, not ours: peak |F_z| over a revolution / k_n is
    # never below the instantaneous |F_z| the PMAC itself read, divided by k_n (same load cell)
    k_n = 1.0 / (np.cos(np.radians(25.0)) ** 2 / 1_421_000.0 + np.sin(np.radians(25.0)) ** 2 / 98_930.0)
    late = pmac["loop_t_s"] > 0.3
    assert np.median(got[late]) >= 0.9 * np.median(np.abs(pmac["fz_n"][late])) / k_n * 1e6


@pytest.mark.slow
@pytest.mark.realtime
def test_third_party_daq_over_the_hub_in_real_time(tmp_path: Path) -> None:
    rig = experiment_rig("linear-groove", compensation="deflection", duration_s=1.0)
    with HubServer(port=0) as hub:
        out, stats = _run(rig, hub.port, f"interface=hilbridge,channel=sensor,port={hub.port},fd=true",
                          f"interface=hilbridge,channel=control,port={hub.port}", tmp_path)
    _check(out, stats, rig, tmp_path / "run")


@pytest.mark.slow
@pytest.mark.realtime
def test_third_party_daq_through_the_slcan_adapter_with_the_stock_slcan_client(tmp_path: Path) -> None:
    # python-can's stock slcan client reads its port one byte per call: about 400 64-byte FD
    # frames/s here, so the sensor wires run at 2.5 kHz (250 force frames/s) for this test
    rig = experiment_rig("linear-groove", compensation="deflection", duration_s=1.0,
                         values={"machine.sample_hz": 2500.0, "daq.sample_hz": 2500.0, "link.frame_target_s": 0.004})
    assert rig.harness.wire("force").samples_per_frame == 10
    force, daq_out = rig.harness.wire("force"), rig.harness.wire("daq_out")
    control_ids = [rig.harness.event(n).can_id for n in ("control", "conditions", "heartbeat_pmac")]
    with HubServer(port=0) as hub:
        adapters = subprocess.Popen([sys.executable, "-c", _ADAPTERS, str(hub.port), str(force.can_id),
                                     ",".join(map(str, control_ids))], stdin=subprocess.PIPE,
                                    stdout=subprocess.PIPE, text=True)
        try:
            assert adapters.stdout is not None
            ptys = dict(adapters.stdout.readline().split()[1:] for _ in range(2))
            out, stats = _run(rig, hub.port,
                              f"interface=slcan,channel={ptys['sensor']},sleep_after_open=0,"
                              "bitrate=1000000,data_bitrate=5000000",
                              f"interface=slcan,channel={ptys['control']},sleep_after_open=0,bitrate=1000000",
                              tmp_path)
        finally:
            adapters.communicate("", timeout=10)  # closing its stdin stops it
    assert stats["rate_hz"] == 2500.0  # read from the DBC of this rig
    assert daq_out.rate_hz == 2500.0
    _check(out, stats, rig, tmp_path / "run")


#: Two emulated CANables in their own process, one per bus. The hub side of each passes only
#: the frames the DAQ reads (like an acceptance filter), so the serial line carries what it can.
_ADAPTERS = """
import sys, can
from bridge.transports.slcan_adapter import SlcanAdapter
port, force_id, control_ids = int(sys.argv[1]), int(sys.argv[2]), [int(i) for i in sys.argv[3].split(",")]
sensor = can.Bus(interface="hilbridge", channel="sensor", port=port, fd=True,
                 can_filters=[{"can_id": force_id, "can_mask": 0x7FF}])
control = can.Bus(interface="hilbridge", channel="control", port=port,
                  can_filters=[{"can_id": i, "can_mask": 0x7FF} for i in control_ids])
with SlcanAdapter(sensor) as a, SlcanAdapter(control) as b:
    print("pty: sensor", a.pty_path, flush=True)
    print("pty: control", b.pty_path, flush=True)
    sys.stdin.read()
sensor.shutdown()
control.shutdown()
"""
