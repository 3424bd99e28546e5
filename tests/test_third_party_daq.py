"""A third-party device in the loop: a DAQ stand-in written with python-can + cantools + the DBC only.

This is the worked example of docs/testing-your-device.md. tests/third_party/daq_standin.py (its
own process, no import of protocols/firmware_sim/bridge) plays the DAQ against the emulated PMAC
and machine, which the ``hilbridge_rig`` fixture (the hilbridge pytest plugin) brings up in real
time with the DAQ left out: once on the rig's bus as the fixture chooses it (vcan0 if it is up,
else a hub), once through the emulated SLCAN adapter with python-can's stock ``slcan`` interface.
With the DAQ external, the PMAC and the machine run co-located (one process, in-process buses,
only the DAQ's wires on the bus: bridge/runtime/colocated.py). The PMAC's logs must show the
predictions the stand-in sent, the recording holds its frames, and the run ends without a fault.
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
import cantools
import numpy as np
import pytest

from bridge.experiments.run import ExperimentRun
from bridge.recording.logfiles import open_log
from bridge.testing import EmulatedRig
from bridge.testing.pytest_plugin import RigFactory

STANDIN = Path(__file__).resolve().parent / "third_party" / "daq_standin.py"


def test_the_standin_imports_nothing_of_the_project() -> None:
    tree = ast.parse(STANDIN.read_text())
    modules = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    modules |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert not modules & {"protocols", "firmware_sim", "bridge", "tests"}
    assert {"can", "cantools"} <= modules


def test_the_plugin_is_installed(pytestconfig: pytest.Config) -> None:
    assert pytestconfig.pluginmanager.has_plugin("hilbridge")  # the pytest11 entry point


def _hardware_priority(pid: int) -> None:
    """A real DAQ (or adapter) has a processor of its own; on a shared test machine its stand-in
    process gets the next best thing where permitted, a real-time priority below the rig's
    (bridge.runtime.os_rt.DEFAULT_PRIORITIES)."""
    with contextlib.suppress(PermissionError, AttributeError):
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(30))


def _run(rig: EmulatedRig, sensor: str, control: str) -> tuple[ExperimentRun, dict]:
    """Start the stand-in on ``sensor``/``control`` (python-can bus specs), then the rig; wait for both."""
    out_json = rig.workdir / "standin.json"
    err = rig.workdir / "standin.stderr"
    standin = subprocess.Popen([sys.executable, str(STANDIN), "--dbc", str(rig.dbc), "--sensor", sensor,
                                "--control", control, "--out", str(out_json), "--duration-s", "120"],
                               stdout=subprocess.PIPE, stderr=err.open("w"), text=True)
    _hardware_priority(standin.pid)
    try:
        assert standin.stdout is not None
        line = standin.stdout.readline()  # it is on the bus: its buses are open
        assert line.strip() == "ready", err.read_text()
        run = rig.run()
        assert standin.wait(60) == 0, err.read_text()
    finally:
        if standin.poll() is None:
            standin.kill()
    return run, json.loads(out_json.read_text())


def _check(rig: EmulatedRig, run: ExperimentRun, stats: dict) -> None:
    out = run.output
    assert "daq" not in out.logs  # external: not started by the orchestrator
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
    # the summary of the run (the groove needs the PMAC's and the machine's logs, not the DAQ's)
    assert run.summary["external"] == ["daq"] and run.summary["max_abs_error_um"] > 0
    # the recording holds the stand-in's frames beside the rig's
    daq_out = rig.rig.harness.wire("daq_out").can_id
    assert rig.recording is not None
    recorded = sum(1 for m in open_log(rig.recording) if m.arbitration_id == daq_out)
    assert recorded >= 0.9 * stats["daq_out_frames"]
    # the emulated rest ran co-located in one process and held real time: no fault
    assert run.summary["faults"] == []
    for node in ("pmac", "machine"):
        assert out.stats[node]["realtime"]["os"]["gc"]  # what the process got of SCHED_FIFO etc.
    assert any(m.arbitration_id == rig.rig.harness.wire("force").can_id for m in open_log(rig.recording))


@pytest.mark.slow
@pytest.mark.realtime
def test_third_party_daq_on_the_rig_fixture(hilbridge_rig: RigFactory) -> None:
    rig = hilbridge_rig("linear-groove", device_under_test="daq", compensation="deflection", duration_s=1.0)
    assert set(rig.buses) == {"sensor", "control"}
    run, stats = _run(rig, rig.bus_spec("sensor"), rig.bus_spec("control"))
    _check(rig, run, stats)


@pytest.mark.slow
@pytest.mark.realtime
def test_third_party_daq_through_the_slcan_adapter_with_the_stock_slcan_client(hilbridge_rig: RigFactory) -> None:
    # python-can's stock slcan client reads its port one byte per call: about 400 64-byte FD
    # frames/s here, so the sensor wires run at 2.5 kHz (250 force frames/s) for this test
    rig = hilbridge_rig("linear-groove", device_under_test="daq", compensation="deflection", duration_s=1.0,
                        transport="hub", settings={"machine.sample_hz": 2500.0, "daq.sample_hz": 2500.0,
                                                   "link.frame_target_s": 0.004})
    harness = rig.rig.harness
    assert harness.wire("force").samples_per_frame == 10
    force, daq_out = harness.wire("force"), harness.wire("daq_out")
    control_ids = [harness.event(n).can_id for n in ("control", "conditions", "heartbeat_pmac")]
    rig.bus_kwargs("sensor")  # starts the rig's hub
    adapters = subprocess.Popen([sys.executable, "-c", _ADAPTERS, str(rig.hub_port), str(force.can_id),
                                 ",".join(map(str, control_ids))], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True)
    _hardware_priority(adapters.pid)  # two CANables: hardware of their own on a real rig
    try:
        assert adapters.stdout is not None
        ptys = dict(adapters.stdout.readline().split()[1:] for _ in range(2))
        run, stats = _run(rig, f"interface=slcan,channel={ptys['sensor']},sleep_after_open=0,"
                          "bitrate=1000000,data_bitrate=5000000",
                          f"interface=slcan,channel={ptys['control']},sleep_after_open=0,bitrate=1000000")
    finally:
        adapters.communicate("", timeout=10)  # closing its stdin stops it
    assert stats["rate_hz"] == 2500.0  # read from the DBC of this rig
    assert daq_out.rate_hz == 2500.0
    _check(rig, run, stats)


#: 1/k_n of the tool (eq. 3–4, Table 1 at 25°), m/N.
COMPLIANCE_M_PER_N = np.cos(np.radians(25.0)) ** 2 / 1_421_000.0 + np.sin(np.radians(25.0)) ** 2 / 98_930.0


def daq_step(force: dict[str, float], daq_out: cantools.database.Message) -> can.Message:
    """A DAQ in six lines: each force sample's |F_z| / k_n as the prediction, same sample index."""
    n = sum(1 for s in daq_out.signals if s.name.startswith("prediction_"))
    values = {"index": force["index"]}
    values |= {f"prediction_{j}": min(abs(force[f"fz_{j}"]) * COMPLIANCE_M_PER_N * 1e6, 99.0) for j in range(n)}
    return can.Message(arbitration_id=daq_out.frame_id, data=daq_out.encode(values), is_fd=True, bitrate_switch=True,
                       is_extended_id=daq_out.is_extended_frame)


@pytest.mark.slow
@pytest.mark.realtime
def test_your_own_device_in_the_test_s_thread(hilbridge_rig: RigFactory) -> None:
    """The test of docs/testing-your-device.md, as it stands there (the device in this process:
    no recording, whose listener would share this process's CPU with it)."""
    rig = hilbridge_rig("linear-groove", device_under_test="daq", compensation="deflection", duration_s=1.0,
                        record=False)
    db = cantools.database.load_file(str(rig.dbc))
    force, daq_out = db.get_message_by_name("force"), db.get_message_by_name("daq_out")
    sent: list[float] = []
    with can.Bus(**rig.bus_kwargs("sensor")) as sensor:
        rig.start()
        while rig.running:
            msg = sensor.recv(0.01)
            if msg is not None and msg.arbitration_id == force.frame_id:
                reply = daq_step(force.decode(msg.data), daq_out)
                sensor.send(reply)
                sent += [v for k, v in daq_out.decode(reply.data).items() if k.startswith("prediction")]
    run = rig.wait()
    assert run.summary["external"] == ["daq"] and len(sent) > 1000
    got = run.logs["pmac"]["daq_value_um"]  # what the PMAC's A/D read on the daq_out pin
    read = got[got > 0]
    assert read.size > 10  # the cut had begun: predictions of a force arrived
    # every value the PMAC read is one of the samples sent here, to one 16-bit count (3 nm):
    # its 2273 Hz A/D picks samples of the 10 kHz stream, it makes up none
    values = np.sort(np.asarray(sent))
    i = np.clip(np.searchsorted(values, read), 1, values.size - 1)
    nearest = np.minimum(np.abs(values[i] - read), np.abs(values[i - 1] - read))
    assert float(nearest.max()) <= 0.0031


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
