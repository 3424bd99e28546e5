"""Co-located real time (bridge/runtime/colocated.py): the emulated devices in one process, only the
wires to an external device on the interface.

The fabric and the process plan are checked without a clock; one test runs ``hilbridge run
--realtime --external daq`` against a DAQ node process of its own on a hub (the wall clock:
marked ``realtime``).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import can
import pytest

from bridge.cli.main import main
from bridge.experiments.registry import experiment_rig
from bridge.rig.hardware import parse_hardware
from bridge.rig.orchestrate import hub_realtime, process_groups
from bridge.runtime.colocated import LocalFabric, LocalPort, RealtimeGroup
from bridge.runtime.node import NodeError
from bridge.runtime.realtime import RealtimeOptions, RealtimeRuntime
from bridge.transports.busmap import hub_map
from bridge.transports.hub import HubServer
from bridge.transports.message import WireMessage


def _frame(can_id: int) -> can.Message:
    return WireMessage.frame(can_id, False, b"\x00" * 8, False)


def test_members_hear_each_other_in_process_and_only_crossing_frames_go_up() -> None:
    rig = experiment_rig("linear-groove")
    h = rig.harness
    up = {n: can.Bus(interface="virtual", channel=f"coloc-{n}", receive_own_messages=False) for n in ("sensor", "control")}
    ext = {n: can.Bus(interface="virtual", channel=f"coloc-{n}") for n in ("sensor", "control")}  # the DAQ's side
    try:
        fabric = LocalFabric(h, ["pmac", "machine"], up)
        pmac, machine = fabric.buses_for("pmac"), fabric.buses_for("machine")
        enc, force, daq_out = (h.wire(n).can_id for n in ("encoder", "force", "daq_out"))
        machine["sensor"].send(_frame(enc))  # to the PMAC only: stays in the process
        machine["sensor"].send(_frame(force))  # to the PMAC and the (external) DAQ: both
        got = [m.arbitration_id for m in iter(lambda: pmac["sensor"].recv(0), None)]
        assert got == [enc, force]
        assert machine["sensor"].recv(0) is None  # nobody hears their own frame
        assert [m.arbitration_id for m in iter(lambda: ext["sensor"].recv(0.5), None)] == [force]
        assert fabric.frames_up == 1
        ext["sensor"].send(_frame(daq_out))  # the external DAQ's frame comes down to every member
        assert fabric.pump() == 1
        assert pmac["sensor"].recv(0).arbitration_id == daq_out
        assert machine["sensor"].recv(0).arbitration_id == daq_out
        # a member that never reads a wire does not get its frames queued; a stopped one gets nothing
        assert isinstance(machine["sensor"], LocalPort)
        machine["sensor"].ignore_ids([daq_out])
        ext["sensor"].send(_frame(daq_out))
        fabric.pump()
        assert machine["sensor"].recv(0) is None and pmac["sensor"].recv(0) is not None
        fabric.close("pmac")
        machine["sensor"].send(_frame(enc))
        assert pmac["sensor"].recv(0) is None
        fabric.shutdown()
    finally:
        for b in (*up.values(), *ext.values()):
            b.shutdown()


@pytest.mark.parametrize("fixed", [(), ("machine",)])
def test_members_share_the_longest_cycle_unless_one_was_given(fixed: tuple[str, ...]) -> None:
    """One schedule per group: the machine's own 1 ms cycle would beat against the PMAC's 1.33 ms
    servo period in one thread; with --cycle-us it keeps what it was given."""
    rig = experiment_rig("linear-groove")
    h = rig.harness
    up = {n: can.Bus(interface="virtual", channel=f"cyc-{n}-{len(fixed)}") for n in ("sensor", "control")}
    try:
        fabric = LocalFabric(h, ["pmac", "machine"], up)
        rts = {d: RealtimeRuntime(rig.make_device(d), h, fabric.buses_for(d),
                                  cycle_ns=1_000_000 if d in fixed else None) for d in ("pmac", "machine")}
        own = {d: rt.default_cycle_ns() for d, rt in rts.items()}
        assert own["machine"] < own["pmac"]  # 1 ms force frames vs the 752 Hz servo period
        RealtimeGroup(list(rts.values()), fabric, h, fixed_cycles=fixed)
        assert rts["pmac"].cycle_ns == own["pmac"]
        assert rts["machine"].cycle_ns == (1_000_000 if fixed else own["pmac"])
        fabric.shutdown()
    finally:
        for b in up.values():
            b.shutdown()


def test_a_bus_to_an_outside_device_needs_an_interface() -> None:
    rig = experiment_rig("linear-groove")
    with pytest.raises(NodeError, match="has no interface"):
        LocalFabric(rig.harness, ["pmac", "machine"], {})
    LocalFabric(rig.harness, list(rig.spec.devices), {}).shutdown()  # everyone in the group: no uplink


def test_process_plan_colocates_the_emulated_devices_only_in_real_time_with_an_external_one() -> None:
    rig = experiment_rig("linear-groove")
    ext = parse_hardware({"daq": "external"})
    assert process_groups(rig, ext, True) == [["pmac", "machine"]]
    assert process_groups(rig, ext, False) == [["pmac"], ["machine"]]
    assert process_groups(rig, None, True) == [["pmac"], ["daq"], ["machine"]]
    own = parse_hardware({"daq": "external", "machine": {"interface": "socketcan", "channel": "can0"}})
    assert process_groups(rig, own, True) == [["pmac"], ["machine"]]  # on its own interfaces: its own process
    opts = RealtimeOptions(cycle_us={"machine": 500.0}, rt_priority={"pmac": 55})
    args = opts.node_args("pmac,machine")
    assert args[args.index("--cycle-us") + 1] == "machine=500.0" and args[args.index("--rt-priority") + 1] == "55"


def test_cli_refuses_colocation_and_external_without_real_time(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "linear-groove", "--external", "daq", "--quiet"]) == 2
    assert "--external needs --realtime" in capsys.readouterr().err
    assert main(["node", "pmac,machine", "-i", "virtual", "-c", "x"]) == 2
    assert "add --realtime" in capsys.readouterr().err
    assert main(["run", "linear-groove", "--realtime", "--external", "lathe", "--quiet", "--transport", "hub"]) == 2
    assert "no device 'lathe'" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.realtime
def test_run_with_an_external_daq_colocates_the_pmac_and_machine(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    rig = experiment_rig("linear-groove", compensation="deflection", duration_s=1.0)
    with HubServer(port=0) as hub:
        hub_realtime(hub)  # a real-time run's hub: SCHED_FIFO where permitted, as hilbridge run gives its own
        # the external DAQ: our own emulated DAQ as a node process on the hub, on its own clock
        daq = subprocess.Popen([sys.executable, "-m", "bridge.cli", "node", "daq", "--realtime", "--heartbeat-misses",
                                "10", *hub_map(rig.harness, "127.0.0.1", hub.port).cli_args(), "--out", str(tmp_path)],
                               stderr=(tmp_path / "daq.stderr").open("w"))
        try:
            summary = tmp_path / "summary.json"
            rc = main(["run", "linear-groove", "--compensation", "deflection", "--realtime", "--external", "daq",
                       "--hub", f"127.0.0.1:{hub.port}", "--duration", "1", "--heartbeat-misses", "10", "--quiet",
                       "--summary", str(summary)])
            assert daq.wait(60) == 0, (tmp_path / "daq.stderr").read_text()[-2000:]
        finally:
            if daq.poll() is None:
                daq.kill()
    err = capsys.readouterr().err
    assert rc == 0, err
    s = json.loads(summary.read_text())
    assert s["external"] == ["daq"] and s["faults"] == []
    rt = s["realtime"]
    assert set(rt) >= {"pmac", "machine"}
    assert rt["pmac"]["links"]["daq_out"]["frames"] > 500  # the external DAQ's estimate reached the PMAC
    assert rt["machine"]["links"]["servo"]["frames"] > 500  # and the servo went machine-wards in process
    assert rt["pmac"]["os"]["gc"] and "sched_fifo_priority" in rt["pmac"]["os"]
    daq_stats = json.loads((tmp_path / "daq.json").read_text())
    assert daq_stats["realtime"]["links"]["force"]["frames"] > 500
