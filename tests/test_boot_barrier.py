"""The boot barrier: its own timeout (run.boot_timeout_s, not the input timeout), scaled with what it
observes (this node's start-up, the slowest peer heard), and an error that names the setting."""

from __future__ import annotations

import re
from collections.abc import Callable

import can
import pytest

from bridge.experiments.registry import experiment_rig
from bridge.runtime.node import BOOT_SCALE, InputTimeout, NodeRuntime
from protocols.frames import EventCodec, Heartbeat, NodeState

RIG = experiment_rig("linear-groove")
H = RIG.harness


class FakeClock:
    """Wall time that moves 0.25 s on every reading: the barrier's minutes pass in milliseconds."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        self.t += 0.25
        return self.t


class ScriptedBus(can.BusABC):
    """A bus that delivers given frames once the clock has passed their time, and swallows what is sent."""

    def __init__(self, clock: FakeClock, frames: list[tuple[float, can.Message]]) -> None:
        self.clock = clock
        self.frames = sorted(frames, key=lambda f: f[0])
        self.channel_info = "scripted"
        super().__init__(channel="scripted")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.frames and self.frames[0][0] <= self.clock.t:
            return self.frames.pop(0)[1], False
        return None, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass


def _heartbeat(node: str, bus: str) -> can.Message:
    e = H.event(f"heartbeat_{node}" if bus == "control" else f"heartbeat_{node}_sensor")
    return can.Message(arbitration_id=e.can_id, is_extended_id=False,
                       data=EventCodec(e).encode(Heartbeat(NodeState.BOOT, 0, 0, 0)))


def _daq(clock: FakeClock, frames: list[tuple[float, can.Message]], **kw: float) -> tuple[NodeRuntime, Callable[[], None]]:
    buses = {b: ScriptedBus(clock, [f for f in frames if f[1].arbitration_id in {x.can_id for x in H.on_bus(b)}])
             for b in H.buses_of("daq")}
    rt = NodeRuntime(RIG.make_device("daq"), H, buses, clock=clock, **kw)  # type: ignore[arg-type]

    def close() -> None:
        for b in buses.values():
            b.shutdown()
    return rt, close


def test_the_boot_timeout_is_its_own_not_the_input_timeout() -> None:
    clock = FakeClock()
    rt, close = _daq(clock, [], input_timeout_s=0.1, boot_timeout_s=5.0)
    try:
        with pytest.raises(InputTimeout) as info:
            rt.boot_barrier()
    finally:
        close()
    assert 5.0 < clock.t < 6.0  # the 5 s boot timeout, not the 0.1 s input timeout
    text = str(info.value)
    assert "never heard machine on control, machine on sensor, pmac on control, pmac on sensor" in text
    assert "raise run.boot_timeout_s (now 5 s; --set run.boot_timeout_s=120)" in text


def test_it_scales_with_this_nodes_own_start_up() -> None:
    clock = FakeClock()
    rt, close = _daq(clock, [], boot_timeout_s=5.0, booted_s=10.0)  # a slow machine: 10 s to start
    try:
        with pytest.raises(InputTimeout, match=r"this node took 10\.0 s to start"):
            rt.boot_barrier()
    finally:
        close()
    assert BOOT_SCALE * 10.0 < clock.t < BOOT_SCALE * 10.0 + 1.0


def test_it_scales_with_the_slowest_peer_heard() -> None:
    clock = FakeClock()
    # the machine is heard after 4 s: the PMAC, slower still, gets 4 x 4 s, not only the 5 s set
    frames = [(4.0, _heartbeat("machine", "control")), (4.0, _heartbeat("machine", "sensor"))]
    rt, close = _daq(clock, frames, boot_timeout_s=5.0)
    try:
        with pytest.raises(InputTimeout) as info:
            rt.boot_barrier()
    finally:
        close()
    assert BOOT_SCALE * 4.0 < clock.t < BOOT_SCALE * 4.5 + 1.0
    assert re.search(r"never heard pmac on control, pmac on sensor \(heard machine on control after [34]\.\d s",
                     str(info.value))


def test_a_late_peer_within_the_scaled_wait_passes() -> None:
    clock = FakeClock()
    frames = [(t, _heartbeat(n, b)) for t, n in ((4.0, "machine"), (15.0, "pmac")) for b in ("control", "sensor")]
    rt, close = _daq(clock, frames, boot_timeout_s=5.0)  # 15 s > 5 s set, but < 4 x 4 s
    try:
        rt.boot_barrier()
    finally:
        close()
    assert 15.0 <= clock.t < 17.0


def test_the_rig_parameter_and_its_default() -> None:
    p = RIG.params.decls["run.boot_timeout_s"]
    assert p.default == 60.0 and p.unit == "s"
    assert experiment_rig("linear-groove", values={"run.boot_timeout_s": "300"}).params.f("run.boot_timeout_s") == 300


def test_the_first_frames_get_the_boot_allowance_then_the_input_timeout_applies() -> None:
    """A producer's first step can take far longer than the rest (lazy imports, compiling its
    kernels on a busy machine): until every input has its first sample the boot limit applies."""
    clock = FakeClock()
    frames = [(1.0, _heartbeat(n, b)) for n in ("machine", "pmac") for b in ("control", "sensor")]
    rt, close = _daq(clock, frames, input_timeout_s=2.0, boot_timeout_s=30.0)
    try:
        with pytest.raises(InputTimeout, match=r"run\.input_timeout_s or run\.boot_timeout_s \(its first frames\)"):
            rt.run()
    finally:
        close()
    assert 30.0 < clock.t < 33.5  # not 2 s after the barrier: 30 s
