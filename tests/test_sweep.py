"""``hilbridge sweep``: grid validation, the results table, failures, resume, and the Dask engine.

Runs are tiny (0.3 s of simulated time). ``bus.ceiling = 0.01`` is a valid parameter that makes
the run itself refuse the harness (the sensor bus is ~44 % loaded), so it is a combination that
passes validation but fails at run time, without simulating anything.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from bridge.cli.main import main
from bridge.experiments.run import run_experiment
from bridge.sweep.runner import (
    SweepError,
    make_spec,
    parse_grid,
    plan_sweep,
    read_table,
    run_sweep,
    write_plots,
    write_tables,
)
from bridge.transports.busmap import Transport

DURATION_S = 0.3


def _spec(grid: list[tuple[str, list[object]]], **kw: object) -> object:
    return make_spec("linear-groove", grid, compensation="deflection", duration_s=DURATION_S, **kw)  # type: ignore[arg-type]


# ----------------------------------------------------------------- validation, before anything runs


@pytest.mark.parametrize(("items", "needle"), [
    (["pmac.loop_hz"], "--grid expects key=v1,v2"),
    (["pmac.loop_hz=376,,752"], "empty value"),
    (["pmac.loop_hz=376", "pmac.loop_hz=752"], "given twice"),
])
def test_parse_grid_refuses_malformed_items(items: list[str], needle: str) -> None:
    with pytest.raises(SweepError, match=needle):
        parse_grid(items)


@pytest.mark.parametrize(("grid", "fixed", "needles"), [
    ([("pmac.loop_hz", ["0", "752"])], {}, ["pmac.loop_hz", "out of range", "range 1 .. 20000 Hz"]),
    ([("pmac.lop_hz", ["752"])], {}, ["unknown parameter 'pmac.lop_hz'", "pmac.loop_hz"]),
    ([("daq.capture", ["old", "best"])], {}, ["daq.capture", "one of old, improved"]),
    ([("run.seed", ["1", "2"])], {}, ["--seeds"]),
    ([("pmac.loop_hz", ["752"])], {"pmac.loop_hz": "376"}, ["both swept", "fixed"]),
    ([("pmac.loop_hz", ["752", "752.0"])], {}, ["752.0 more than once"]),
    ([("pmac.compensation", ["none"])], {}, ["pmac.compensation is given twice"]),
])
def test_bad_grids_are_refused_naming_the_key(grid: list[tuple[str, list[str]]], fixed: dict[str, str],
                                              needles: list[str]) -> None:
    with pytest.raises(SweepError) as info:
        _spec(grid, fixed=fixed)  # type: ignore[arg-type]
    for needle in needles:
        assert needle in str(info.value)


def test_cli_refuses_an_out_of_range_value_before_running(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["sweep", "linear-groove", "--grid", "daq.sample_hz=5000,1e6", "--out", str(tmp_path / "s"),
                 "--quiet"])
    assert code == 2
    err = capsys.readouterr().err
    assert "daq.sample_hz" in err and "range 100 .. 100000 Hz" in err
    assert not (tmp_path / "s").exists()  # nothing started


def test_plan_is_every_combination_times_seeds_with_stable_ids() -> None:
    spec = _spec([("pmac.loop_hz", ["376", "752", "1504"]), ("pmac.alpha", ["0.95", "0.99"])], seeds=2)
    runs = plan_sweep(spec)  # type: ignore[arg-type]
    assert len(runs) == 3 * 2 * 2
    assert len({r.run_id for r in runs}) == len(runs)
    assert [(dict(r.params)["pmac.loop_hz"], dict(r.params)["pmac.alpha"], r.seed) for r in runs[:3]] == [
        (376.0, 0.95, 1), (376.0, 0.95, 2), (376.0, 0.99, 1)]
    # the same values spelled differently are the same run (ids come from the typed values)
    again = plan_sweep(_spec([("pmac.loop_hz", [376, 752.0, "1504.0"]), ("pmac.alpha", [0.95, "0.990"])],  # type: ignore[arg-type]
                             seeds=2))
    assert [r.run_id for r in again] == [r.run_id for r in runs]
    other = plan_sweep(make_spec("linear-groove", [("pmac.loop_hz", ["376"])], compensation="none",
                                 duration_s=DURATION_S))
    assert other[0].run_id != runs[0].run_id


# ----------------------------------------------------------------- running: table, failures, resume


def test_sweep_table_failure_interrupt_and_resume(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sweep"
    args = ["sweep", "linear-groove", "--compensation", "deflection", "--grid", "bus.ceiling=0.8,0.01",
            "--duration", str(DURATION_S), "--workers", "2", "--out", str(out), "--quiet"]
    assert main(args) == 1  # one run failed: reported, and the sweep went on
    rows = read_table(out / "results.csv")
    assert [r["bus.ceiling"] for r in rows] == [0.8, 0.01]  # plan order, typed values
    ok, bad = rows
    assert ok["status"] == "ok" and ok["error"] is None
    assert bad["status"] == "failed" and "sensor" in bad["error"] and bad["max_abs_error_um"] is None
    # the same code path as `hilbridge run`: the sweep's row equals a direct run's summary exactly
    direct = run_experiment("linear-groove", compensation="deflection", transport=Transport.VIRTUAL,
                            duration_s=DURATION_S, settings={"bus.ceiling": 0.8}, seed=1).summary
    assert ok["profile_sha256"] == direct["profile_sha256"]
    assert ok["max_abs_error_um"] == pytest.approx(direct["max_abs_error_um"], rel=0, abs=0)
    saved = json.loads((out / ok["summary_path"]).read_text())
    assert saved["summary"]["logs_sha256"] == direct["logs_sha256"]

    pa = pytest.importorskip("pyarrow.parquet")
    table = pa.read_table(out / "results.parquet")
    assert table.num_rows == 2 and table.column("status").to_pylist() == ["ok", "failed"]
    assert table.schema.field("max_abs_error_um").type == "double"

    # an existing sweep is not silently redone; --resume skips everything finished
    assert main(args) == 2
    assert "--resume" in capsys.readouterr().err
    spec = make_spec("linear-groove", parse_grid(["bus.ceiling=0.8,0.01"]), compensation="deflection",
                     duration_s=DURATION_S)
    res = run_sweep(spec, out, workers=1, resume=True, progress=False)
    assert (res.skipped, res.executed, res.finished, res.failed) == (2, 0, 2, 1)
    res = run_sweep(spec, out, workers=1, resume=True, retry_failed=True, progress=False)
    assert (res.skipped, res.executed, res.failed) == (1, 1, 1)  # deterministic failure fails again


def test_interrupted_sweep_resumes_where_it_stopped(tmp_path: Path) -> None:
    spec = make_spec("linear-groove", parse_grid(["pmac.loop_hz=376,752", "bus.ceiling=0.01"]),
                     compensation="deflection", duration_s=DURATION_S)

    def interrupt(row: dict[str, object]) -> None:
        raise KeyboardInterrupt

    first = run_sweep(spec, tmp_path, workers=2, progress=False, on_row=interrupt)
    assert first.interrupted and first.finished == 1
    assert len(read_table(tmp_path / "results.csv")) == 1  # the table holds what finished
    second = run_sweep(spec, tmp_path, workers=2, progress=False, resume=True)
    assert not second.interrupted and (second.skipped, second.executed, second.finished) == (1, 1, 2)
    assert sorted(r["pmac.loop_hz"] for r in read_table(tmp_path / "results.csv")) == [376.0, 752.0]


def test_plots_one_png_per_metric_and_swept_key(tmp_path: Path) -> None:
    spec = make_spec("linear-groove", parse_grid(["pmac.alpha=0.9,0.99", "daq.capture=old,improved"]),
                     compensation="deflection", duration_s=DURATION_S)
    res = run_sweep(spec, tmp_path, workers=2, progress=False, metrics=["max_abs_error_um", "rms_error_um"],
                    plots_dir=tmp_path / "img")
    names = sorted(p.name for p in res.plots)
    assert names == ["max_abs_error_um-vs-daq.capture.png", "max_abs_error_um-vs-pmac.alpha.png",
                     "rms_error_um-vs-daq.capture.png", "rms_error_um-vs-pmac.alpha.png"]
    for p in res.plots:
        assert p.parent == tmp_path / "img" and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plots_skip_failed_rows_and_metrics_without_values(tmp_path: Path) -> None:
    rows = [{"status": "ok", "seed": s, "a": a, "b": b, "err_um": a * len(b) + s, "mf": None}
            for s in (1, 2) for a in (1.0, 2.0, 8.0) for b in ("x", "yy")]
    rows.append({"status": "failed", "seed": 1, "a": 4.0, "b": "x", "err_um": None, "mf": None})
    paths = write_plots(rows, ["a", "b"], tmp_path, metrics=["err_um", "mf"])
    assert sorted(p.name for p in paths) == ["err_um-vs-a.png", "err_um-vs-b.png"]  # mf has no value


# ----------------------------------------------------------------- optional extras


def test_without_pyarrow_csv_is_written_and_the_note_says_what_to_install(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # import pyarrow -> ImportError
    csv_path, pq_path, note = write_tables(tmp_path, [{"run_id": "a", "status": "ok", "x": 1.5}])
    assert pq_path is None and "pip install hilbridge[sweep]" in note
    assert read_table(csv_path) == [{"run_id": "a", "status": "ok", "x": 1.5}]


def test_scheduler_without_dask_says_what_to_install(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)
    spec = make_spec("linear-groove", parse_grid(["pmac.alpha=0.9"]), duration_s=DURATION_S)
    with pytest.raises(SweepError, match=r"pip install hilbridge\[sweep\]"):
        run_sweep(spec, tmp_path, scheduler="tcp://127.0.0.1:1", progress=False)


def test_the_same_sweep_on_a_dask_cluster_gives_the_same_rows(tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    spec = make_spec("linear-groove", parse_grid(["pmac.alpha=0.9,0.99", "bus.ceiling=0.8"]),
                     compensation="deflection", duration_s=DURATION_S)
    local = run_sweep(spec, tmp_path / "local", workers=2, progress=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        remote = run_sweep(spec, tmp_path / "dask", scheduler=cluster.scheduler_address, progress=False)
    assert remote.engine.startswith("Dask cluster at tcp://127.0.0.1:") and "2 workers" in remote.engine
    assert [r["status"] for r in remote.rows] == ["ok", "ok"]
    key = ("run_id", "profile_sha256", "max_abs_error_um", "rms_error_um")
    assert [[r[k] for k in key] for r in remote.rows] == [[r[k] for k in key] for r in local.rows]
