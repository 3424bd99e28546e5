"""The node runtime in virtual time, with two small devices in a feedback loop.

``Plant`` integrates the controller's command (x' = u) at 10 kHz and reports x at 1 kHz;
``Controller`` runs u = k (r - x) at 500 Hz. The loop's result must not depend on
how the two are scheduled, and a stopped producer must be named, not waited on forever.
"""

from __future__ import annotations

import hashlib
import threading

import can
import numpy as np
import pytest

from bridge.runtime.node import InputTimeout, NodeError, NodeRuntime
from bridge.runtime.schedulers import run_cooperative
from firmware_sim.base import Device, DeviceState, Inputs, Outputs, Params, pin_in, pin_out
from protocols.frames import Command, Control, Mode, NodeState
from protocols.wires import BusSpec, EventFrame, EventKind, Harness, StreamWire, WireKind


def make_harness(aligned: bool = True) -> Harness:
    return Harness(
        buses=(BusSpec("b", fd=True, data_bitrate=5_000_000),),
        wires=(
            StreamWire("cmd", "ctl", ("plant",), WireKind.ANALOG, ("u",), "V", rate_hz=500.0, bus="b",
                       can_id=0x100, samples_per_frame=1, latency_s=100e-6),
            StreamWire("pos", "plant", ("ctl",), WireKind.ANALOG, ("x",), "V", rate_hz=1000.0, bus="b",
                       can_id=0x180, samples_per_frame=4, latency_s=3.1e-3),
        ),
        events=(
            EventFrame("control", EventKind.CONTROL, "ctl", "b", 0x010, ("plant",), latency_s=100e-6,
                       aligned_to="cmd" if aligned else None),
            EventFrame("heartbeat_ctl", EventKind.HEARTBEAT, "ctl", "b", 0x701, ("plant",)),
            EventFrame("heartbeat_plant", EventKind.HEARTBEAT, "plant", "b", 0x703, ("ctl",)),
        ),
    )


class Plant(Device):
    name = "plant"
    PINS = (pin_in("cmd", WireKind.ANALOG, 1), pin_out("pos", WireKind.ANALOG, 1))

    def reset(self) -> None:
        self.x = 0.0
        self.k = 0  # physics tick index at 10 kHz
        self.emitted = 0
        self.xs: list[float] = []
        self.stopped_at: int | None = None

    def advance(self, t_end_ns: int, inputs: Inputs, outputs: Outputs) -> None:
        dt = 1e-4
        while self.k * 100_000 < t_end_ns:
            t = self.k * 100_000
            while self.emitted * 1_000_000 <= t:  # report x at 1 kHz
                outputs.emit("pos", [[self.x]])
                self.emitted += 1
            u = inputs.at("cmd", t)[0]
            self.x += u * dt
            self.xs.append(self.x)
            self.k += 1
        while self.emitted * 1_000_000 < t_end_ns:
            outputs.emit("pos", [[self.x]])
            self.emitted += 1

    def on_event(self, t_ns: int, event, outputs: Outputs) -> None:  # type: ignore[no-untyped-def]
        if isinstance(event, Control) and event.command is Command.STOP:
            self.stopped_at = t_ns
            self.state = DeviceState.DONE

    def logs(self) -> dict[str, np.ndarray]:
        return {"x": np.array(self.xs)}


class Controller(Device):
    name = "ctl"
    PINS = (pin_out("cmd", WireKind.ANALOG, 1), pin_in("pos", WireKind.ANALOG, 1))

    def __init__(self, params: Params, harness: Harness, *, gain: float = 20.0, end_s: float = 0.5) -> None:
        self.gain = gain
        self.end_ns = round(end_s * 1e9)
        super().__init__(params, harness)

    def reset(self) -> None:
        self.k = 0

    def advance(self, t_end_ns: int, inputs: Inputs, outputs: Outputs) -> None:
        while self.k * 2_000_000 < t_end_ns:
            t = self.k * 2_000_000
            if t >= self.end_ns:
                outputs.send("control", Control(Command.STOP, Mode.NONE, 0, -(-t // 1000)))
                self.state = DeviceState.DONE
                return
            x = inputs.at("pos", t)[0]
            outputs.emit("cmd", [[self.gain * (1.0 - x)]])
            self.k += 1


def _run_pair(threaded: bool, channel: str, aligned: bool = True, **ctl_kw: float) -> tuple[Plant, Controller]:
    h = make_harness(aligned)
    plant, ctl = Plant(Params(()), h), Controller(Params(()), h, **ctl_kw)
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(2)]
    try:
        rp = NodeRuntime(plant, h, {"b": buses[0]}, input_timeout_s=5)
        rc = NodeRuntime(ctl, h, {"b": buses[1]}, input_timeout_s=5)
        if threaded:
            th = threading.Thread(target=rp.run)
            th.start()
            rc.run()
            th.join(10)
        else:
            run_cooperative([rp, rc])
    finally:
        for b in buses:
            b.shutdown()
    return plant, ctl


def test_loop_converges_and_stop_event_applies_at_its_stamp_plus_latency() -> None:
    plant, _ = _run_pair(False, "t1")
    x = plant.logs()["x"]
    # u = 20 (1 - x): a first-order loop with tau = 50 ms settles within 0.5 s.
    assert x[-1] == pytest.approx(1.0, abs=0.01)
    # STOP sent at the 0.5 s controller tick, stamped 500000 us, latency 100 us.
    assert plant.stopped_at == 500_100_000
    assert len(x) == 5001  # physics ticks t < 500.1 ms


def test_same_result_cooperative_and_threaded() -> None:
    a, _ = _run_pair(False, "t2")
    b, _ = _run_pair(True, "t3")
    ha = hashlib.sha256(a.logs()["x"].tobytes()).hexdigest()
    hb = hashlib.sha256(b.logs()["x"].tobytes()).hexdigest()
    assert ha == hb


def test_unaligned_events_progress_through_null_messages_with_the_same_result() -> None:
    a, _ = _run_pair(False, "t9", aligned=True)
    b, _ = _run_pair(False, "t10", aligned=False)
    c, _ = _run_pair(True, "t11", aligned=False)
    assert np.array_equal(a.logs()["x"], b.logs()["x"])
    assert np.array_equal(a.logs()["x"], c.logs()["x"])


def test_gain_moves_the_result_the_way_physics_says() -> None:
    slow, _ = _run_pair(False, "t4", gain=2.0, end_s=0.2)
    fast, _ = _run_pair(False, "t5", gain=20.0, end_s=0.2)
    # x(0.2 s) = 1 - exp(-k t): 0.33 for k = 2, 0.98 for k = 20 (discretisation shifts it slightly).
    assert slow.logs()["x"][-1] == pytest.approx(1 - np.exp(-0.4), abs=0.03)
    assert fast.logs()["x"][-1] == pytest.approx(1 - np.exp(-4.0), abs=0.03)


def test_missing_producer_is_named_after_timeout() -> None:
    h = make_harness()
    t = [0.0]
    bus = can.Bus(interface="virtual", channel="t6")
    try:
        rp = NodeRuntime(Plant(Params(()), h), h, {"b": bus}, input_timeout_s=1.0, clock=lambda: t[0])
        rp.poll()  # advances to the first horizon, then starves
        rp.poll()
        t[0] = 2.0
        with pytest.raises(InputTimeout, match="wire 'cmd' from ctl"):
            rp.check_timeout()
    finally:
        bus.shutdown()


def test_deadlock_is_reported_with_what_each_node_waits_for() -> None:
    h = make_harness()
    bus_a = can.Bus(interface="virtual", channel="t7a")
    bus_b = can.Bus(interface="virtual", channel="t7b")  # not connected: frames never arrive
    try:
        rp = NodeRuntime(Plant(Params(()), h), h, {"b": bus_a})
        rc = NodeRuntime(Controller(Params(()), h), h, {"b": bus_b})
        with pytest.raises(NodeError, match=r"deadlock.*plant.*wire 'cmd'"):
            run_cooperative([rp, rc])
    finally:
        bus_a.shutdown()
        bus_b.shutdown()


def test_unknown_id_and_short_frame_are_reported_and_nothing_else_changes() -> None:
    h = make_harness()
    a = can.Bus(interface="virtual", channel="t8")
    b = can.Bus(interface="virtual", channel="t8")
    try:
        rp = NodeRuntime(Plant(Params(()), h), h, {"b": a})
        b.send(can.Message(arbitration_id=0x555, data=b"\x01", is_extended_id=False))
        b.send(can.Message(arbitration_id=0x100, data=b"\x00", is_extended_id=False))
        rp.poll()
        assert any("unknown ID 0x555" in e for e in rp.frame_errors)
        assert any("'cmd'" in e and "needs 4" in e for e in rp.frame_errors)
        assert rp.inputs["cmd"].n == 0
    finally:
        a.shutdown()
        b.shutdown()


def test_next_output_and_the_sources_needed_to_reach_it() -> None:
    """A node needs a producer's frames before its next frame can leave only while that
    producer's horizon is short of the frame's end; an ended producer is needed no more."""
    full = make_harness()
    # without the plant's heartbeat (the first one is due at t = 0, before any frame)
    h = Harness(buses=full.buses, wires=full.wires,
                events=tuple(e for e in full.events if e.name != "heartbeat_plant"))
    with can.Bus(interface="virtual", channel="next_output") as bus:
        rp = NodeRuntime(Plant(Params(()), h), h, {"b": bus})
        # pos: 1 kHz, 4 samples per frame -> the first frame is out once samples 0..3 are (t > 3 ms)
        assert rp.next_output_ns() == 3_000_001
        # cmd holds nothing yet (horizon 100 us): the controller is needed, by its stream and its promise
        assert rp.needed_sources() == {("ctl", "b")}
        rp.end_producer("ctl", 0, NodeState.STOPPED)
        assert rp.needed_sources() == set()
    with can.Bus(interface="virtual", channel="next_output") as bus:
        rc = NodeRuntime(Controller(Params(()), full), full, {"b": bus})
        # its heartbeat at t = 0 comes first; then cmd (500 Hz, 1 sample per frame) at t = 0 too
        assert rc.next_output_ns() == 1
        # pos's horizon (3.1 ms of latency) is past it: nothing is needed to get there
        assert rc.needed_sources() == set()
