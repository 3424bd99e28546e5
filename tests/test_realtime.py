"""Real-time mode (bridge/runtime/realtime.py): latest-value inputs, the shared epoch, faults survived.

The process tests run the thesis rig's three nodes in real time on a hub for about a second
of wall time. Sleeping there is the point (the nodes follow the wall clock); no assertion
depends on exact timing: bounds are generous, and the measured numbers are in the stats.
"""

from __future__ import annotations

import io
import json
import subprocess
import time
from pathlib import Path

import can
import numpy as np
import pytest

from bridge.experiments.registry import experiment_rig
from bridge.rig.config import Rig
from bridge.rig.hardware import split_config
from bridge.rig.orchestrate import hub_realtime, node_command, run_rig
from bridge.runtime.epoch import EpochGate, read_epoch
from bridge.runtime.logstore import read_node_logs
from bridge.runtime.realtime import MIN_CYCLE_NS, RealtimeOptions, RealtimeRuntime
from bridge.runtime.results import EXIT_FAULT
from bridge.runtime.streams import ArrivalStamp, LatestValueStore
from bridge.runtime.traffic import TRAFFIC_WINDOW_NS
from bridge.transports.busmap import Transport, hub_map
from bridge.transports.hub import HubServer
from bridge.transports.reconnect import ReconnectingBus
from firmware_sim.base import MemoryLogStore
from firmware_sim.pmac import LOG_COLUMNS
from protocols.frames import EventCodec, Fault, FaultCode
from protocols.wires import Node


def test_latest_value_store_holds_gaps_and_drops_late_frames() -> None:
    rig = experiment_rig("linear-groove")
    s = LatestValueStore(rig.harness.wire("force"), ArrivalStamp())
    frame = np.ones((10, 3))
    s.store(0, frame * 1.0)
    s.store(20, frame * 3.0)  # samples 10..19 never came: held at the last value
    s.store(10, frame * 2.0)  # ... and come too late: dropped, the newer values stay
    assert s.n == 30 and s.held_samples == 10 and s.late_frames == 1
    v = s.read(np.array([-1, 0, 9, 10, 19, 20, 29, 30, 45]))[:, 0]
    # before the first sample 0; held 1.0 over the gap; the latest (3.0) for samples not received
    assert list(v) == [0.0, 1.0, 1.0, 1.0, 1.0, 3.0, 3.0, 3.0, 3.0]
    assert s.stale_reads == 2


def test_cycle_is_the_shortest_output_frame_period_at_least_1_ms() -> None:
    rig = experiment_rig("linear-groove")
    expected = {"pmac": rig.harness.wire("servo").period_ns,  # one loop tick, 1/752 Hz
                "machine": MIN_CYCLE_NS,  # encoder frames every 400 us: 2-3 per 1 ms cycle
                "daq": 10 * rig.harness.wire("daq_out").period_ns}  # a 10-sample block, 1 ms
    for node, cycle in expected.items():
        buses = {b: can.Bus(interface="virtual", channel=f"rt-cycle-{node}-{b}") for b in rig.harness.buses_of(node)}
        try:
            assert RealtimeRuntime(rig.make_device(node), rig.harness, buses).cycle_ns == cycle
        finally:
            for b in buses.values():
                b.shutdown()


def test_a_real_time_node_defers_its_traffic_log_with_its_device_logs() -> None:
    """Every log a node writes while it runs is one of its ``log_books``, which a real-time loop
    defers to the slack after a cycle: the traffic log's 1 MiB chunk, written inside a cycle,
    had stalled the loop for 3-9 ms every few seconds."""
    rig = experiment_rig("linear-groove")
    buses = {b: can.Bus(interface="virtual", channel=f"rt-books-{b}") for b in rig.harness.buses_of("pmac")}
    try:
        rt = RealtimeRuntime(rig.make_device("pmac"), rig.harness, buses)
        assert rt.traffic.book in rt.log_books and rt.device.logbook in rt.log_books
        store = MemoryLogStore()
        rt.traffic.attach(store)
        for book in rt.log_books:
            book.defer_flushes()
        table = rt.traffic.book.tables["traffic"]
        for w in range(2 * table.chunk_rows):  # two chunks' worth of windows, one row each
            rt.traffic.add("sensor", w * TRAFFIC_WINDOW_NS, 8, False, False, 3)
        written = [len(c["count"]) for c in store.chunks.get("traffic", []) if len(c["count"])]
        assert written == [] and rt.traffic.book.due  # nothing written inside add: it waits for the slack
        assert rt.traffic.book.flush_due()
        written = [len(c["count"]) for c in store.chunks["traffic"] if len(c["count"])]
        assert written == [2 * table.chunk_rows - 1]  # every closed window, in the slack (the last is open)
    finally:
        for b in buses.values():
            b.shutdown()


def test_epoch_handshake_and_bad_epoch_lines() -> None:
    out = io.StringIO()
    assert read_epoch(io.StringIO("epoch 123456789\n"), out) == 123456789
    assert out.getvalue() == "ready\n"
    with pytest.raises(Exception, match="orchestrator went away"):
        read_epoch(io.StringIO(""), io.StringIO())
    with pytest.raises(Exception, match="not an integer"):
        read_epoch(io.StringIO("epoch soon\n"), io.StringIO())
    assert RealtimeOptions(heartbeat_misses=9, cycle_us={"machine": 1000}).node_args("machine") == [
        "--heartbeat-misses", "9", "--cycle-us", "1000.0"]


def test_reconnecting_bus_survives_a_hub_restart_and_logs_the_gap() -> None:
    hub = HubServer(port=0)
    port = hub.start()

    def make() -> can.BusABC:
        return can.Bus(interface="hilbridge", channel="c", port=port, connect_timeout_s=0.5)

    bus = ReconnectingBus(make, name="test", retry_s=0.005)
    try:
        hub.stop()
        deadline = time.monotonic() + 5
        while not bus.outages and time.monotonic() < deadline:
            bus.recv(0.01)  # notices the closed connection
        bus.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))  # while down: dropped
        assert bus.outages and bus.outages[0].sends_dropped >= 1 and bus.up_since_ns < 0
        hub = HubServer(port=port)
        hub.start()
        peer = can.Bus(interface="hilbridge", channel="c", port=port)
        try:
            while bus.outages[-1].up_ns is None and time.monotonic() < deadline:
                bus.recv(0.01)  # reconnects
            assert bus.outages[-1].up_ns is not None and bus.up_since_ns > 0
            bus.send(can.Message(arbitration_id=0x124, data=b"\x02", is_extended_id=False))
            got = peer.recv(5.0)
            assert got is not None and got.arbitration_id == 0x124  # and goes on
        finally:
            peer.shutdown()
    finally:
        bus.shutdown()
        hub.stop()


# -- three node processes in real time ----------------------------------------------------------


def _start(rig: Rig, port: int, wd: Path, options: RealtimeOptions) -> tuple[dict[str, subprocess.Popen[str]], int]:
    wd.mkdir(parents=True, exist_ok=True)
    config = wd / "rig.toml"
    config.write_text(rig.to_toml())
    busmap = hub_map(rig.harness, "127.0.0.1", port)
    procs = {n: subprocess.Popen(node_command(n, busmap, config, wd, realtime=options), stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, stderr=(wd / f"{n}.stderr").open("w"), text=True)
             for n in rig.spec.devices}
    epoch = EpochGate(procs, "pmac", None).release(timeout_s=120)
    assert epoch is not None, {n: (wd / f"{n}.stderr").read_text()[-2000:] for n in procs}
    return procs, epoch


def _wait_wall(t_ns: int) -> None:
    """Real time: the nodes follow the wall clock, so the test waits for it (not a synchronisation)."""
    while time.monotonic_ns() < t_ns:
        time.sleep(0.005)


def _finish(procs: dict[str, subprocess.Popen[str]], wd: Path, skip: tuple[str, ...] = (),
            faulted: tuple[str, ...] = ()) -> dict[str, dict]:
    """Wait for the nodes; those in ``faulted`` must exit EXIT_FAULT (the run ended in a fault), the others 0."""
    stats = {}
    for n, p in procs.items():
        code = p.wait(60)
        if n in skip:
            continue
        assert code == (EXIT_FAULT if n in faulted else 0), (wd / f"{n}.stderr").read_text()[-3000:]
        stats[n] = json.loads((wd / f"{n}.json").read_text())
    return stats


@pytest.mark.slow
@pytest.mark.realtime
def test_killed_node_is_noticed_the_pmac_zeroes_its_outputs_latches_a_fault_and_says_so(tmp_path: Path) -> None:
    rig = experiment_rig("linear-groove", compensation="deflection", duration_s=4.0)
    with HubServer(port=0) as hub:
        hub_realtime(hub)
        listener = can.Bus(interface="hilbridge", channel="control", port=hub.port)
        # 10 missed heartbeats (100 ms): on a shared 2-core machine a starved node can be silent
        # for tens of ms without having died; the default is 4 (40 ms, docs/benchmarks.md)
        procs, epoch = _start(rig, hub.port, tmp_path, RealtimeOptions(heartbeat_misses=10))
        try:
            _wait_wall(epoch + 600_000_000)
            procs["daq"].kill()  # SIGKILL: no final heartbeat, the link just goes quiet
            kill_wall_s = time.time()
            stats = _finish(procs, tmp_path, skip=("daq",), faulted=("pmac", "machine"))
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.kill()
        frames = []
        msg = listener.recv(0.5)
        while msg is not None:
            frames.append(msg)
            msg = listener.recv(0.0)
        listener.shutdown()
    pmac = stats["pmac"]
    hb = pmac["realtime"]["heartbeats"]["daq"]
    assert hb["lost"]
    assert hb["lost_after_ms"] >= 100  # 10 missed 10 ms heartbeats, never earlier
    assert hb["lost_after_ms"] < 1000  # generous: 100 ms + one cycle on an idle machine
    codec = EventCodec(rig.harness.event("fault_pmac"))
    faults = [(m.timestamp, codec.decode(m.data)) for m in frames if m.arbitration_id == codec.frame.can_id]
    lost = [(ts, f) for ts, f in faults if isinstance(f, Fault) and f.code == FaultCode.HEARTBEAT_LOST]
    assert lost and lost[0][1].detail == Node.DAQ.value and lost[0][1].severity == 2
    assert 0 < lost[0][0] - kill_wall_s < 2.0  # the fault frame followed the kill
    z, _ = read_node_logs(tmp_path, "pmac")  # hilbridge node --out DIR: DIR/pmac.logs/
    servo = np.stack([z["x_servo_v"], z["y_servo_v"], z["z_servo_v"]], axis=1)
    state = z["state"]
    assert np.abs(servo[: len(servo) // 2]).max() > 0  # it was servoing
    assert np.all(servo[-1] == 0.0)  # killed axes: 0 V out
    assert state[-1] == 3  # FAULT latched (pmac _STATE_CODE)
    assert "state" in LOG_COLUMNS
    notes = " ".join(t for _, t in pmac["notes"])
    assert "heartbeat of daq lost" in notes and "all axes killed" in notes
    # and it is loud: the fault in words on stderr, and in the statistics the summary reads
    err = (tmp_path / "pmac.stderr").read_text()
    assert "the run ended in a fault: heartbeat of daq lost after" in err
    assert "the run ended in a fault: FAULT: fatal fault 0x1005" in err
    assert {f["kind"] for f in pmac["faults"]} >= {"heartbeat", "device"}
    # the machine heard the PMAC's fault and stopped; nothing was lost on the links that lived
    assert stats["machine"]["realtime"]["stop_reason"] == "inputs ended"
    for node in ("pmac", "machine"):
        for wire, link in stats[node]["realtime"]["links"].items():
            if link["from"] != "daq":
                assert link["lost_frames"] == link["duplicated_frames"] == link["out_of_order_frames"] == 0, wire


@pytest.mark.slow
@pytest.mark.realtime
def test_hub_restart_mid_run_clients_reconnect_go_on_and_log_the_gap(tmp_path: Path) -> None:
    rig = experiment_rig("linear-groove", compensation="deflection", duration_s=2.0)
    hub = HubServer(port=0)
    port = hub.start()
    hub_realtime(hub)
    procs, epoch = _start(rig, port, tmp_path, RealtimeOptions(heartbeat_misses=10))
    try:
        _wait_wall(epoch + 700_000_000)
        hub.stop()
        hub = HubServer(port=port)  # the same address, as a restarted daemon
        hub.start()
        hub_realtime(hub)
        stats = _finish(procs, tmp_path)
    finally:
        hub.stop()
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    for node, s in stats.items():
        rt = s["realtime"]
        assert rt["outages"], node
        assert all(o["gap_ms"] > 0 for o in rt["outages"])
        assert not any(h["lost"] for h in rt["heartbeats"].values()), (node, rt["heartbeats"])
    # every node went on after the gap, to the end of the run
    assert stats["pmac"]["t_done_s"] > 1.9
    enc = stats["pmac"]["realtime"]["links"]["encoder"]
    assert enc["frames"] > 0.9 * 1.0 * 2500  # well past the 0.7 s before the restart
    assert enc["lost_frames"] > 0  # the gap: sent while the hub was away


@pytest.mark.slow
@pytest.mark.realtime
def test_realtime_rig_on_a_hub_at_another_loopback_address(tmp_path: Path) -> None:
    """Multi-host in miniature: the hub on 127.0.0.2, the nodes connecting to it over TCP; the
    machine's buses come from the config's [hardware] table (as a device on its own interfaces)."""
    rig = experiment_rig("linear-groove", compensation="deflection", duration_s=0.8)
    with HubServer(host="127.0.0.2", port=0) as hub:
        hub_realtime(hub)
        cfg = tmp_path / "rig.toml"
        cfg.write_text("".join(f'[hardware.machine.{b}]\ninterface = "hilbridge"\nchannel = "{b}"\n'
                               f'host = "127.0.0.2"\nport = {hub.port}\n' for b in ("sensor", "control")))
        _, hardware = split_config(cfg, tmp_path / "cfg")
        stock = can.Bus(interface="socketcand", channel="control", host="127.0.0.2", port=hub.port)
        out = run_rig(rig, Transport.HUB, hub_address=("127.0.0.2", hub.port), hardware=hardware,
                      realtime=RealtimeOptions(heartbeat_misses=10), workdir=tmp_path / "run")
        heard = stock.recv(1.0)  # python-can's stock socketcand client on the same hub
        stock.shutdown()
    assert heard is not None
    for node, s in out.stats.items():
        rt = s["realtime"]
        assert rt["cycles"] > 0 and rt["jitter_us"]["p50"] is not None, node
        for wire, link in rt["links"].items():
            assert link["frames"] > 0, (node, wire)
            assert link["latency_us"]["p50"] is not None
            # TCP loses nothing: every gap in a sample counter would be a bug
            assert link["lost_frames"] == link["duplicated_frames"] == link["out_of_order_frames"] == 0, (node, wire)
    assert out.sim_time_s > 0.75
    # the machine opened what its [hardware] table says; the others the run's hub map (reconnecting)
    assert f"buses: hilbridge hub 127.0.0.2:{hub.port} channel sensor" in (tmp_path / "run" / "machine.stderr").read_text()
    assert "buses: reconnecting hilbridge hub" in (tmp_path / "run" / "pmac.stderr").read_text()


def test_cli_refuses_real_time_in_one_process_and_hardware_without_real_time(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from bridge.cli.main import main

    assert main(["run", "linear-groove", "--realtime", "--transport", "virtual", "--quiet"]) == 2
    assert "--transport hub" in capsys.readouterr().err
    cfg = tmp_path / "rig.toml"
    cfg.write_text('[hardware]\ndaq = "external"\n')
    assert main(["run", "linear-groove", "--config", str(cfg), "--quiet"]) == 2
    assert "needs --realtime" in capsys.readouterr().err
    assert main(["run", "linear-groove", "--cycle-us", "machine=400", "--quiet"]) == 2
    assert "needs --realtime" in capsys.readouterr().err
