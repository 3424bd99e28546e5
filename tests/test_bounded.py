"""What a node keeps in memory does not grow with the session: input stores, traffic, notes, statistics."""

from __future__ import annotations

import numpy as np
import pytest

from bridge.experiments.registry import experiment_rig
from bridge.runtime.bounded import FAULTS_KEPT, SUB_BUCKETS, Distribution, NoteLog
from bridge.runtime.node import NodeError, NodeRuntime
from bridge.runtime.streams import ArrivalStamp, InStream, LatestValueStore
from bridge.runtime.traffic import TRAFFIC_COLUMNS, TRAFFIC_WINDOW_NS, TrafficLog
from bridge.transports.direct import DirectBus
from firmware_sim.base import INPUT_LOOKBACK_NS


def _store(done: list[int]) -> InStream:
    s = InStream(experiment_rig("linear-groove").harness.wire("force"))
    s.done_ns = lambda: done[0]
    return s


def test_an_input_store_keeps_what_its_consumer_can_still_read() -> None:
    done = [0]
    s = _store(done)
    period = s.wire.period_ns
    sizes = []
    for k in range(3000):  # 30 s of force samples, the consumer 0.1 s behind the producer
        s.store(k * 100, np.full((100, 3), float(k)))
        done[0] = max(0, (k * 100 - 1000) * period)
        sizes.append(len(s.data))
    per_lookback = INPUT_LOOKBACK_NS // period
    assert s.n == 300_000 and s.first > 0
    assert max(sizes) <= 4 * (per_lookback + 1000)  # about twice what can still be read, never the run
    # every sample the consumer may still read is there, in its row
    k = (done[0] - INPUT_LOOKBACK_NS) // period
    assert s.first <= k and s.data[k - s.first + 1, 0] == k // 100


def test_a_read_of_a_dropped_sample_is_an_error_not_a_stale_value() -> None:
    rig = experiment_rig("linear-groove")
    buses = {b.name: DirectBus(b.name) for b in rig.harness.buses}
    rt = NodeRuntime(rig.make_device("daq"), rig.harness, buses)
    s = rt.inputs["force"]
    rt.t_done_ns = 10 * INPUT_LOOKBACK_NS
    for k in range(300):
        s.store(k * 1000, np.ones((1000, 3)))  # type: ignore[attr-defined]
    assert s.first > 0
    t_ok = rt.t_done_ns - INPUT_LOOKBACK_NS
    assert rt.sample("force", np.array([t_ok, rt.t_done_ns])).shape == (2, 3)
    assert rt.at("force", t_ok)[0] == 1.0
    with pytest.raises(NodeError, match="oldest held"):
        rt.sample("force", np.array([0]))
    with pytest.raises(NodeError, match="oldest held"):
        rt.at("force", 0)


def test_the_real_time_store_is_bounded_too() -> None:
    w = experiment_rig("linear-groove").harness.wire("force")
    done = [0]
    s = LatestValueStore(w, ArrivalStamp())
    s.done_ns = lambda: done[0]
    for k in range(2000):
        s.store(k * 100, np.full((100, 3), float(k)))
        done[0] = k * 100 * w.period_ns
    assert len(s.data) <= 4 * (INPUT_LOOKBACK_NS // w.period_ns)
    idx = np.array([s.n - 1, (done[0] - INPUT_LOOKBACK_NS) // w.period_ns])
    assert list(s.read(idx)[:, 0]) == [1999.0, float(idx[1] // 100)]


def test_traffic_keeps_one_window_open_and_counts_every_frame() -> None:
    rig = experiment_rig("linear-groove")
    tr = TrafficLog(rig.harness)
    expect: dict[tuple[str, int], int] = {}
    rng = np.random.default_rng(3)
    for t_ns in range(0, 2_000_000_000, 250_000):  # 2 s, a send every 250 us
        bus = ("sensor", "control")[int(rng.integers(2))]
        n = int(rng.integers(1, 4))
        tr.add(bus, t_ns, 8, False, False, n)
        key = (bus, t_ns // TRAFFIC_WINDOW_NS)
        expect[key] = expect.get(key, 0) + n
        assert len(tr._open) <= 2  # the open window only (one row per bus and frame kind)
    table = tr.result()
    assert list(table) == list(TRAFFIC_COLUMNS)
    names = [b.name for b in rig.harness.buses]
    got: dict[tuple[str, int], int] = {}
    for b, w, c in zip(table["bus"], table["window"], table["count"], strict=True):
        got[(names[int(b)], int(w))] = got.get((names[int(b)], int(w)), 0) + int(c)
    assert got == expect
    assert tr.frames_by_bus() == {b: sum(v for (bb, _), v in expect.items() if bb == b) for b in ("sensor", "control")}


def test_notes_keep_the_first_and_the_latest() -> None:
    notes = NoteLog(kept=10)
    for i in range(1000):
        notes.append((i, f"n{i}"))
    kept = [t for t, _ in notes]
    assert kept == [0, 1, 2, 3, 4, 995, 996, 997, 998, 999] and notes.dropped == 990 and len(notes) == 10
    assert FAULTS_KEPT >= 100


def test_distribution_percentiles_within_its_resolution() -> None:
    rng = np.random.default_rng(7)
    x = (rng.lognormal(10, 1.2, 50_001)).astype(np.int64) - 5000  # ns, some negative
    d = Distribution()
    for v in x:
        d.append(int(v))
    assert len(d) == x.size and d.min == int(x.min()) and d.max == int(x.max())
    for q in (0, 1, 10, 50, 90, 99, 100):
        exact = float(np.percentile(x, q, method="lower"))
        assert abs(d.percentile(q) - exact) <= abs(exact) / SUB_BUCKETS + 1, q  # type: ignore[operator]
    small = Distribution()
    for v in (5, 7, 9, 100):
        small.append(v)
    assert small.percentile(50) == 7.0  # exact below SUB_BUCKETS ns
    assert Distribution().percentiles_us() == {"p50": None, "p99": None, "max": None}
    # the histogram has a fixed size however many values it holds
    assert d._pos.size == Distribution()._pos.size


def test_frames_after_a_gap_are_a_bounded_queue() -> None:
    from bridge.runtime.streams import MAX_GAP_FRAMES, LostSamples

    s = _store([0])
    spf = s.shape[0]
    s.store(0, np.ones((spf, 3)))  # then frame 1 is lost, and the later ones wait for it
    with pytest.raises(LostSamples) as lost:
        for k in range(2, MAX_GAP_FRAMES + 3):
            s.store(k * spf, np.ones((spf, 3)))
    assert (lost.value.first, lost.value.last) == (spf, 2 * spf - 1)
    assert len(s.future) == MAX_GAP_FRAMES
