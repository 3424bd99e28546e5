"""Frames lost, duplicated and reordered on a link (bridge/transports/faults.py), in virtual and real time.

Virtual time must absorb duplicates and reorders (the result is bit-identical to a clean
run) and turn a lost frame into an error that names the wire and the missing sample;
real time must count every fault (from the sample counters) and hold the last value.
Error frames from an interface are counted and noted.
"""

from __future__ import annotations

import itertools
import threading
import time

import can
import numpy as np
import pytest

from bridge.runtime.node import NodeError, NodeRuntime
from bridge.runtime.realtime import RealtimeRuntime
from bridge.runtime.schedulers import run_cooperative
from bridge.transports.faults import CAN_ERR_PROT, FaultSpec, FaultSpecError, FaultyBus
from firmware_sim.base import Params
from tests._rt_devices import RAMP_ID, SPF, Sink, Source, pair_harness

_ch = itertools.count()


def _virtual_pair(spec: FaultSpec | None, ack_latency_s: float = 10e-3,
                  keep: list[FaultyBus] | None = None) -> tuple[Sink, FaultyBus, NodeRuntime]:
    h = pair_harness(ack_latency_s)
    channel = f"faults-{next(_ch)}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(2)]
    fb = FaultyBus(buses[0], spec or FaultSpec(), ids={RAMP_ID})
    if keep is not None:
        keep.append(fb)
    src, sink = Source(Params(()), h), Sink(Params(()), h)
    rk = NodeRuntime(sink, h, {"b": buses[1]}, input_timeout_s=5)
    try:
        run_cooperative([NodeRuntime(src, h, {"b": fb}, input_timeout_s=5), rk])
    finally:
        fb.shutdown()
        buses[1].shutdown()
    return sink, fb, rk


def test_fault_spec_parses_and_refuses_bad_input() -> None:
    assert FaultSpec.parse("drop=0.01, dup=0.02,reorder=0.03,seed=7") == FaultSpec(0.01, 0.02, 0.03, 0.0, 7)
    with pytest.raises(FaultSpecError, match="probability"):
        FaultSpec(drop=1.5)
    with pytest.raises(FaultSpecError, match="> 1"):
        FaultSpec(drop=0.6, duplicate=0.6)
    with pytest.raises(FaultSpecError, match="KEY=VALUE"):
        FaultSpec.parse("loss=0.1")
    with pytest.raises(FaultSpecError, match="not a number"):
        FaultSpec.parse("drop=lots")


def test_faults_are_seeded_the_same_seed_the_same_faults() -> None:
    def faults(seed: int) -> list[tuple[str, int, bytes]]:
        _, fb, _ = _virtual_pair(FaultSpec(duplicate=0.1, reorder=0.1, seed=seed))
        return fb.log

    assert faults(3) == faults(3)
    assert faults(3) != faults(4)


def test_virtual_time_absorbs_duplicates_and_reorders_bit_identically() -> None:
    clean, _, _ = _virtual_pair(None)
    faulty, fb, rk = _virtual_pair(FaultSpec(duplicate=0.1, reorder=0.1, seed=5))
    assert fb.counts.duplicated > 0 and fb.counts.reordered > 0  # the faults really happened
    assert faulty.values == clean.values  # and changed nothing
    s = rk.inputs["ramp"]
    # the runtime's store saw each of them: a duplicate is an index already held, a swap
    # puts a frame ahead of its predecessor
    assert (s.duplicates, s.reordered) == (fb.counts.duplicated, fb.counts.reordered)
    assert not s.future


def test_virtual_time_lost_frame_in_a_loop_is_an_error_naming_wire_and_sample() -> None:
    keep: list[FaultyBus] = []
    with pytest.raises(NodeError) as err:
        _virtual_pair(FaultSpec(drop=0.05, seed=1), keep=keep)
    # the first frame the link lost starts at the sample the consumer is stuck before
    first_lost = next(int.from_bytes(d[:2], "little") for f, _, d in keep[0].log if f == "drop")
    text = str(err.value)
    assert "'ramp' from src" in text and f"holding {first_lost} samples" in text


def test_virtual_time_lost_frame_before_the_producer_ends_is_not_a_silent_hold() -> None:
    # a loose loop: the source runs to its end before the sink notices the gap
    with pytest.raises(NodeError, match=r"ramp.*sample"):
        _virtual_pair(FaultSpec(drop=0.05, seed=1), ack_latency_s=0.5)


def _realtime_pair(spec: FaultSpec, extra: list[can.Message] | None = None) -> tuple[RealtimeRuntime, FaultyBus]:
    h = pair_harness()
    channel = f"faults-rt-{next(_ch)}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(3)]
    fb = FaultyBus(buses[0], spec, ids={RAMP_ID})
    src, sink = Source(Params(()), h), Sink(Params(()), h)
    src.end = 500  # 0.5 s, 125 frames
    epoch = time.monotonic_ns() + 150_000_000
    rs = RealtimeRuntime(src, h, {"b": fb}, epoch_ns=epoch, spin_ns=0)
    rk = RealtimeRuntime(sink, h, {"b": buses[1]}, epoch_ns=epoch, spin_ns=0)
    for m in extra or []:
        buses[2].send(m)  # arrives before the epoch: the sink reads it first
    th = threading.Thread(target=rs.run)
    th.start()
    try:
        rk.run()
    finally:
        th.join(10)
        fb.shutdown()
        for b in buses[1:]:
            b.shutdown()
    return rk, fb


@pytest.mark.realtime
def test_real_time_counts_every_injected_fault_and_holds_the_last_value() -> None:
    rk, fb = _realtime_pair(FaultSpec(drop=0.08, duplicate=0.08, reorder=0.08, seed=2))
    c = fb.counts
    assert c.dropped and c.duplicated and c.reordered
    link = rk.realtime_stats()["links"]["ramp"]
    # SampleCounter: a drop loses its samples; a swap loses the first one's (it comes late,
    # out of order) — unless the very last frame was dropped, which nothing after it reveals
    trailing = 1 if fb.log and fb.log[-1][0] == "drop" and int.from_bytes(fb.log[-1][2][:2], "little") \
        == (500 // SPF - 1) * SPF else 0
    assert link["lost_frames"] == c.dropped + c.reordered - trailing
    assert link["duplicated_frames"] == c.duplicated
    assert link["out_of_order_frames"] == c.reordered
    # latest value: every value the sink read is a ramp sample (a held one where frames were lost)
    v = np.asarray(rk.device.values)  # type: ignore[attr-defined]
    assert np.all(np.diff(v) >= -1e-12)  # never goes back: a late frame never overwrites a newer value
    counts = np.round(v / 0.001)
    assert np.allclose(v, counts * 0.001, atol=3.1e-4)  # on the ramp grid, up to one 16-bit count


@pytest.mark.realtime
def test_error_frames_and_bus_off_are_counted_and_noted() -> None:
    errors = [can.Message(arbitration_id=CAN_ERR_PROT, is_error_frame=True, data=bytes(8)) for _ in range(3)]
    errors.append(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8)))  # CAN_ERR_BUSOFF
    errors.append(can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes([0, 0x10, 0, 0, 0, 0, 0, 0])))
    rk, _ = _realtime_pair(FaultSpec(), extra=errors)
    rt = rk.realtime_stats()
    counts = rt["error_frames"]["b"]
    assert counts["protocol"] == 3 and counts["bus-off"] == 1
    assert counts["controller"] == 1 and counts["rx-passive"] == 1
    assert rt["bus_off"] == {"b": 1}
    notes = " ".join(t for _, t in rk.notes)
    assert "BUS-OFF" in notes and "protocol" in notes
    assert rt["links"]["ramp"]["lost_frames"] == 0  # error frames are not data
