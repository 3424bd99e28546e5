"""Device logs in bounded chunks, on disk, read back by range: the same values as one array in memory."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import firmware_sim.base as base
from bridge.analysis.hashing import logs_hash
from bridge.experiments.registry import experiment_rig
from bridge.rig.orchestrate import run_rig
from bridge.runtime.logstore import (
    ArrayColumn,
    DiskLogStore,
    LogStoreError,
    StoredColumn,
    StoredLogs,
    column,
    row_blocks,
    rows_between,
    searchsorted,
)
from bridge.transports.busmap import Transport
from firmware_sim.base import LogBook, MemoryLogStore
from firmware_sim.testing import ArrayInputs, CollectOutputs


def _run_logs(duration_s: float = 0.4) -> str:
    rig = experiment_rig("linear-groove", compensation="deflection", duration_s=duration_s)
    return logs_hash(run_rig(rig, Transport.DIRECT).logs)


def test_chunk_size_cannot_change_a_logged_value(monkeypatch: pytest.MonkeyPatch) -> None:
    reference = _run_logs()
    monkeypatch.setattr(base, "LOG_CHUNK_BYTES", 1500)  # chunks of a few rows and blocks: every boundary
    monkeypatch.setattr(base, "LOG_CHUNK_BLOCKS", 3)
    assert _run_logs() == reference


def test_a_table_holds_at_most_one_chunk_in_memory() -> None:
    book = LogBook()
    store = MemoryLogStore()
    book.attach(store)
    seen: list[int] = []

    def derive(raw: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        seen.append(len(raw["t"]))
        return {"t_s": raw["t"] * 1e-9, "f": raw["f"]}

    t = book.table("x", {"t": (), "f": (3,)}, derive)
    for k in range(20_000):
        t.append(np.arange(k * 7, k * 7 + 7), np.full((7, 3), float(k)))
        assert t._rows < t.chunk_rows and len(t._pending) < base.LOG_CHUNK_BLOCKS
    logs = book.result()
    assert max(seen) <= t.chunk_rows + 7 and len(seen) >= 9
    assert np.array_equal(logs["t_s"], np.arange(140_000) * 1e-9)
    assert logs["f"].shape == (140_000, 3) and logs["f"][-1, 0] == 19_999


def test_deferred_flushes_wait_for_the_loop_and_stay_bounded(tmp_path: Path) -> None:
    """A real-time loop's log book: full tables wait for flush_due (in the slack after a cycle),
    hold at most LOG_DEFERRED_CHUNKS_MAX chunks when the loop never calls it, and give the same
    values as the book that flushes at once."""
    def fill(book: LogBook, flush_every: int | None) -> tuple[dict[str, np.ndarray], int]:
        t = book.table("x", {"t": (), "f": (3,)}, lambda raw: {"t_s": raw["t"] * 1e-9, "f": raw["f"]})
        most = 0
        for k in range(3_000):
            t.append(np.arange(k * 7, k * 7 + 7), np.full((7, 3), float(k)))
            most = max(most, t._rows)
            if flush_every and k % flush_every == 0:
                book.flush_due()
        return dict(book.result()), most

    reference, _ = fill(LogBook(), None)
    book = LogBook()
    book.attach(DiskLogStore(tmp_path / "a.logs"))
    book.defer_flushes(chunk_bytes=2_000)
    logs, most = fill(book, flush_every=5)
    chunk_rows = 2_000 // 32
    assert most < chunk_rows + 5 * 7 + 7  # flushed by the loop within 5 appends of being due
    for key in reference:
        assert np.array_equal(np.asarray(logs[key]), reference[key])

    starved = LogBook()
    starved.defer_flushes(chunk_bytes=2_000)
    logs, most = fill(starved, flush_every=None)
    assert chunk_rows * 2 < most <= base.LOG_DEFERRED_CHUNKS_MAX * chunk_rows + 7  # waits, but not forever
    assert not starved.due
    for key in reference:
        assert np.array_equal(np.asarray(logs[key]), reference[key])


def test_an_empty_table_still_has_its_columns_and_shapes() -> None:
    book = LogBook()
    book.table("x", {"k": None, "f": (3,), "g": ()}, lambda raw: {"f_n": raw["f"], "g": raw["g"] * 2.0})
    logs = book.result({"s": np.array([1.0])})
    assert logs["f_n"].shape == (0, 3) and logs["g"].shape == (0,) and list(logs["s"]) == [1.0]


def test_disk_store_round_trip_and_npy_files(tmp_path: Path) -> None:
    store = DiskLogStore(tmp_path / "n.logs")
    store.append("a", {"a_t_s": np.arange(5) * 0.1, "b": np.ones((5, 3))})
    store.append("a", {"a_t_s": np.arange(5, 9) * 0.1, "b": np.zeros((4, 3))})
    store.append("c", {"c": np.zeros(0, dtype=np.int64)})
    logs = store.result({"static": np.array([1.0, 2.0])})
    assert isinstance(logs, StoredLogs)
    assert list(logs) == ["a_t_s", "b", "c", "static"]
    assert np.array_equal(logs["a_t_s"], np.arange(9) * 0.1)
    assert logs["b"].shape == (9, 3) and logs["b"][:5].sum() == 15 and logs["b"][5:].sum() == 0
    assert logs["c"].dtype == np.int64 and logs["c"].shape == (0,)
    # every column is a plain .npy, valid after every chunk
    assert np.load(tmp_path / "n.logs" / "b.npy").shape == (9, 3)
    assert np.load(tmp_path / "n.logs" / "a_t_s.npy", mmap_mode="r")[8] == 0.8
    col = logs.column("b")
    assert len(col) == 9 and np.array_equal(col.read(3, 7), logs["b"][3:7])
    assert [s for s, _ in col.blocks(4)] == [0, 4, 8]
    assert np.array_equal(np.concatenate([b for _, b in col.blocks(4)]), logs["b"])
    assert logs.chunk_rows["a"] == [5, 4]


def test_disk_store_refuses_what_it_cannot_hold(tmp_path: Path) -> None:
    store = DiskLogStore(tmp_path / "x")
    with pytest.raises(LogStoreError, match="different lengths"):
        store.append("a", {"p": np.zeros(3), "q": np.zeros(4)})
    store.append("a", {"p": np.zeros(3)})
    with pytest.raises(LogStoreError, match="does not extend"):
        store.append("a", {"p": np.zeros((2, 2))})
    with pytest.raises(LogStoreError, match=r"no logs\.json"):
        StoredLogs(tmp_path / "nothing")


@pytest.mark.parametrize("values", [np.arange(10_000) * 0.25, np.repeat(np.arange(50.0), 200)])
def test_searchsorted_on_disk_equals_numpys(tmp_path: Path, values: np.ndarray) -> None:
    store = DiskLogStore(tmp_path / "s")
    store.append("t", {"t": values})
    disk = store.result({}).column("t")
    mem = ArrayColumn(values)
    for v in (-1.0, 0.0, 3.3, 24.75, 49.0, 1e9, float(values[5000])):
        for side in ("left", "right"):
            expect = int(np.searchsorted(values, v, side=side))  # type: ignore[call-overload]
            assert searchsorted(disk, v, side) == searchsorted(mem, v, side) == expect
    assert rows_between(disk, 1.0, 2.0) == (int(np.searchsorted(values, 1.0)), int(np.searchsorted(values, 2.0, "right")))
    assert list(row_blocks(disk, 10, 35, 10)) == [(10, 20), (20, 30), (30, 35)]


def test_a_device_alone_logs_the_same_in_memory_and_on_disk(tmp_path: Path) -> None:
    rig = experiment_rig("linear-groove")

    def run(store: base.LogStore | None) -> dict[str, np.ndarray]:
        dev = rig.make_device("daq")
        if store is not None:
            dev.logbook.attach(store)
        n = 4000
        force = np.sin(np.arange(n) / 7.0)[:, None] * np.array([[0.1, 0.2, 0.5]])
        inputs = ArrayInputs(rig.harness, {"force": force})
        out = CollectOutputs()
        for k in range(1, 40):
            dev.advance(k * 10_000_000 // 4, inputs, out)
        return {k: np.asarray(v) for k, v in dev.logs().items()}

    mem = run(None)
    disk = run(DiskLogStore(tmp_path / "daq.logs"))
    assert mem.keys() == disk.keys()
    for k in mem:
        assert mem[k].dtype == disk[k].dtype and np.array_equal(mem[k], disk[k]), k
    assert column(mem, "daq_t_s").read(0, 3).shape == (3,)


def test_interpolation_in_blocks_equals_numpys(monkeypatch: pytest.MonkeyPatch) -> None:
    import bridge.runtime.logstore as logstore
    from bridge.analysis.correlation import interp_column

    monkeypatch.setattr(logstore, "BLOCK_BYTES", 8 * 1000)  # blocks of 1000 rows: 100 block boundaries
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.5, 1.5, 100_000)) * 1e-4
    v = rng.standard_normal((t.size, 3))
    # random instants, the samples' own instants (block boundaries among them) and both ends
    x = np.concatenate([rng.uniform(t[0] - 1, t[-1] + 1, 5000), t[::997], t[999::1000], [t[0], t[-1]]])
    got = interp_column(x, ArrayColumn(t), ArrayColumn(v), 2)
    assert np.array_equal(got, np.interp(x, t, v[:, 2]))


def test_the_groove_analysis_is_the_same_in_small_blocks(monkeypatch: pytest.MonkeyPatch) -> None:
    import bridge.runtime.logstore as logstore
    from bridge.analysis.correlation import cross_correlation_table
    from bridge.analysis.groove import bus_load_series, run_data
    from bridge.experiments.registry import EXPERIMENTS

    rig = experiment_rig("linear-groove", compensation="deflection", duration_s=1.0)
    out = run_rig(rig, Transport.DIRECT)
    exp = EXPERIMENTS["linear-groove"]

    def analysis() -> tuple[dict, list, dict]:
        d = run_data(rig, out)
        s = {k: v for k, v in dict(exp.summarize(rig, out)).items() if k != "wall_time_s"}
        return s, [(r.key, r.r, r.n) for r in cross_correlation_table(rig, d, out.logs)], bus_load_series(rig, out)

    whole, rows, load = analysis()
    monkeypatch.setattr(logstore, "BLOCK_BYTES", 4096)  # hundreds of block boundaries in every column
    exp._cached = None  # type: ignore[attr-defined]  # the experiment keeps the last run's RunData
    small, rows2, load2 = analysis()
    # the mean of the peak-to-mean ratio is summed block by block: equal to the last bits only
    assert small.pop("force_peak_to_mean") == pytest.approx(whole.pop("force_peak_to_mean"), rel=1e-12)
    assert small == whole and rows2 == rows
    assert load2.keys() == load.keys() and all(np.array_equal(load[b][i], load2[b][i]) for b in load for i in (0, 1))


def test_a_column_never_closed_keeps_every_complete_row(tmp_path: Path) -> None:
    """The header gets its row count when the logs are taken; a node that dies before that
    leaves files whose complete rows are still read (counted from the file's size)."""
    store = DiskLogStore(tmp_path / "n.logs")
    store.append("a", {"a_t_s": np.arange(5) * 0.1, "b": np.ones((5, 3))})
    store.append("a", {"a_t_s": np.arange(5, 8) * 0.1, "b": np.full((3, 3), 2.0)})
    with (tmp_path / "n.logs" / "b.npy").open("ab") as f:
        f.write(b"\x00" * 7)  # half a row: a write the process did not finish
    t, b = StoredColumn(tmp_path / "n.logs" / "a_t_s.npy"), StoredColumn(tmp_path / "n.logs" / "b.npy")
    assert np.array_equal(t.read(), np.arange(8) * 0.1)
    assert b.shape == (8, 3) and b.read()[-1].tolist() == [2.0, 2.0, 2.0]
    logs = store.result({})  # closed: the headers hold the counts, np.load reads them
    assert np.load(tmp_path / "n.logs" / "a_t_s.npy").shape == (8,)
    assert np.array_equal(np.asarray(logs["a_t_s"]), np.arange(8) * 0.1)


def test_the_bus_load_series_of_a_long_run_is_bounded() -> None:
    """A run of 4 x BUS_LOAD_POINTS windows gives at most BUS_LOAD_POINTS points per bus, each the
    mean of the merged 10 ms windows; a short run keeps its 10 ms windows."""
    from bridge.analysis.groove import BUS_LOAD_POINTS, bus_load_series, bus_load_windows_merged
    from bridge.runtime.results import RunOutput
    from bridge.runtime.traffic import TRAFFIC_COLUMNS, TRAFFIC_WINDOW_NS

    rig = experiment_rig("linear-groove")
    bus = [b.name for b in rig.harness.buses].index("sensor")
    windows = 4 * BUS_LOAD_POINTS
    win = np.arange(windows, dtype=np.int64)
    count = 1 + win % 4  # 1, 2, 3, 4 frames in consecutive windows: a mean of 2.5 over four
    table = dict(zip(TRAFFIC_COLUMNS, (np.full(windows, bus), win, np.full(windows, 8), np.zeros(windows, np.int64),
                                       np.zeros(windows, np.int64), count), strict=True))
    sim_s = (windows - 1) * TRAFFIC_WINDOW_NS / 1e9
    run = RunOutput(Transport.DIRECT, {}, {"pmac": {}}, 1.0, sim_s, traffic={"pmac": table})
    assert bus_load_windows_merged(sim_s) == 4
    t, load = bus_load_series(rig, run)["sensor"]
    assert len(t) == len(load) == BUS_LOAD_POINTS
    assert np.allclose(np.diff(t), 4 * TRAFFIC_WINDOW_NS / 1e9)
    assert np.allclose(load, load[0]) and load[0] > 0  # every point: the same 1+2+3+4 frames

    short = RunOutput(Transport.DIRECT, {}, {"pmac": {}}, 1.0, 0.05,
                      traffic={"pmac": {k: v[:5] for k, v in table.items()}})
    t5, load5 = bus_load_series(rig, short)["sensor"]
    assert list(t5) == pytest.approx([0.005, 0.015, 0.025, 0.035, 0.045])
    assert load5[1] / load5[0] == pytest.approx(2.0) and load[0] / load5[0] == pytest.approx(2.5)


def test_a_time_budget_writes_only_the_chunks_that_fit_and_starves_none() -> None:
    """flush_due(budget_ns): the oldest due table whose timed chunk writes fit the slack left;
    one passed over LOG_FLUSH_PASSES_MAX times is written anyway, before it would reach the
    bound where its chunks go at once inside a device step."""
    book = LogBook()
    book.defer_flushes(chunk_bytes=800)
    wide = book.table("wide", {"t": (), "f": (9,)})
    narrow = book.table("narrow", {"u": (), "g": ()})

    def fill(t: base.LogTable, n: int) -> None:
        for k in range(n):
            t.append(np.array([float(k)]), *(np.ones((1, 9)),) if t is wide else (np.array([1.0]),))

    fill(wide, wide.chunk_rows)
    fill(narrow, narrow.chunk_rows)
    assert book.due == [wide, narrow]
    assert book.flush_due(10**9) and wide.flush_cost_ns > 0  # untimed: tried at once, then timed
    fill(wide, wide.chunk_rows)
    assert book.due == [narrow, wide]
    wide.flush_cost_ns, narrow.flush_cost_ns = 800_000, 50_000
    assert book.flush_due(200_000) and book.due == [wide]  # the narrow chunk fits, the wide does not
    for _ in range(base.LOG_FLUSH_PASSES_MAX):
        assert not book.flush_due(200_000)
    assert book.due == [wide] and wide.passed_over == base.LOG_FLUSH_PASSES_MAX
    assert book.flush_due(200_000) and not book.due and wide.passed_over == 0  # starved no longer
    assert not book.flush_due(10**9)  # nothing due
    fill(wide, wide.chunk_rows)
    fill(narrow, narrow.chunk_rows)
    wide.flush_cost_ns = 800_000
    assert book.flush_due(200_000) and book.due == [wide] and wide.passed_over == 1  # a younger one went first
