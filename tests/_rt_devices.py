"""Two tiny devices on one bus for the fault and real-time tests.

``Source`` (node ``src``) emits a ramp v_k = k · 0.001 V on wire ``ramp`` at 1 kHz, 4 samples
a frame, for ``end`` samples; ``Sink`` (node ``sink``) reads it at 2 kHz and emits an ``ack``
at 100 Hz, which ``Source`` consumes with a latency of ``ack_latency_s`` — a loose loop: with
a long latency the source may run far ahead of the sink (and finish first).
"""

from __future__ import annotations

import numpy as np

from firmware_sim.base import Device, DeviceState, Inputs, Outputs, pin_in, pin_out
from protocols.wires import BusSpec, EventFrame, EventKind, Harness, StreamWire, WireKind

RAMP_ID = 0x100
SPF = 4


def pair_harness(ack_latency_s: float = 10e-3) -> Harness:
    return Harness(
        buses=(BusSpec("b", fd=True, data_bitrate=5_000_000),),
        wires=(
            StreamWire("ramp", "src", ("sink",), WireKind.ANALOG, ("v",), "V", rate_hz=1000.0, bus="b",
                       can_id=RAMP_ID, samples_per_frame=SPF, latency_s=4e-3),
            StreamWire("ack", "sink", ("src",), WireKind.ANALOG, ("v",), "V", rate_hz=100.0, bus="b",
                       can_id=0x110, samples_per_frame=1, latency_s=ack_latency_s),
        ),
        events=(
            EventFrame("heartbeat_src", EventKind.HEARTBEAT, "src", "b", 0x701, ("sink",), rate_hz=100.0),
            EventFrame("heartbeat_sink", EventKind.HEARTBEAT, "sink", "b", 0x702, ("src",), rate_hz=100.0),
            EventFrame("fault_sink", EventKind.FAULT, "sink", "b", 0x082, ("src",)),
        ),
    )


class Source(Device):
    name = "src"
    PINS = (pin_out("ramp", WireKind.ANALOG, 1), pin_in("ack", WireKind.ANALOG, 1))
    end = 200

    def reset(self) -> None:
        self.k = 0

    def advance(self, t_end_ns: int, inputs: Inputs, outputs: Outputs) -> None:
        while self.k * 1_000_000 < t_end_ns:
            if self.k >= self.end:
                self.state = DeviceState.DONE
                return
            outputs.emit("ramp", [[self.k * 0.001]])
            self.k += 1


class Sink(Device):
    name = "sink"
    PINS = (pin_in("ramp", WireKind.ANALOG, 1), pin_out("ack", WireKind.ANALOG, 1))

    def reset(self) -> None:
        self.k = 0
        self.j = 0
        self.values: list[float] = []
        self.faults: list[object] = []

    def advance(self, t_end_ns: int, inputs: Inputs, outputs: Outputs) -> None:
        while self.j * 10_000_000 < t_end_ns:
            outputs.emit("ack", [[0.0]])
            self.j += 1
        while self.k * 500_000 < t_end_ns:
            self.values.append(float(inputs.at("ramp", self.k * 500_000)[0]))
            self.k += 1

    def on_event(self, t_ns: int, event: object, outputs: Outputs) -> None:  # type: ignore[override]
        self.faults.append(event)

    def logs(self) -> dict[str, np.ndarray]:
        return {"v": np.array(self.values)}
