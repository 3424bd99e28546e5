"""``hilbridge report`` / ``hilbridge compare`` from files alone, and the correlation table."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from mcap.reader import make_reader
from scipy import stats

from bridge.analysis.correlation import (
    VARIABLES,
    cross_correlation_table,
    pearson,
    resample,
    time_of_x,
)
from bridge.analysis.groove import RunData, run_data
from bridge.cli.main import main
from bridge.experiments.registry import load_recording
from bridge.experiments.run import run_experiment
from bridge.recording.mcap_io import McapRecorder
from bridge.transports.busmap import Transport


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    d = tmp_path_factory.mktemp("runs")
    out = {}
    for comp in ("none", "deflection"):
        path = d / f"{comp}.mcap"
        report_dir = d / f"{comp}-run-report" if comp == "deflection" else None  # a `run --report` dir
        summary = run_experiment("linear-groove", compensation=comp, transport=Transport.VIRTUAL, duration_s=0.5,
                                 record=path, report_dir=report_dir).summary
        out[comp] = (path, summary)
    return out


def test_report_from_the_file_alone(runs: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src, summary = runs["deflection"]
    path = tmp_path / "x.mcap"
    path.write_bytes(src.read_bytes())
    out = tmp_path / "x-report"  # the default: next to the file
    assert main(["report", str(path)]) == 0
    assert capsys.readouterr().out.strip() == str(out / "report.md")
    for name in ("profile.png", "error.png", "forces.png", "busload.png", "profile.csv", "correlation.csv"):
        assert (out / name).stat().st_size > 0, name
    stored = json.loads((out / "summary.json").read_text())
    assert stored["profile_sha256"] == summary["profile_sha256"]
    assert stored["max_abs_error_um"] == summary["max_abs_error_um"]
    md = (out / "report.md").read_text()
    assert "## Cross-correlation with the measured profile" in md and "Captured maximum force (DAQ)" in md
    with (out / "correlation.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["key"] for r in rows] == [v.key for v in VARIABLES]
    assert all(np.isfinite(float(r["r"])) and -1 <= float(r["r"]) <= 1 for r in rows)


def test_correlation_against_scipy_and_its_invariances(runs: dict[str, Any]) -> None:
    r = load_recording(runs["none"][0])
    d = run_data(r.rig, r.require_run())
    rows = {row.key: row for row in cross_correlation_table(r.rig, d, r.require_run().logs)}
    t_x = time_of_x(r.require_run().logs["pmac"], d.x_mm)
    profile = -d.measured_depth_um
    for var in VARIABLES:
        v, inside = resample(var, r.require_run().logs, d.x_mm, t_x)
        # scipy's Pearson r is the independent reference (rtol: float64 summation order only)
        ref = stats.pearsonr(profile[inside], v[inside]).statistic
        assert rows[var.key].r == pytest.approx(ref, rel=1e-9, abs=1e-12), var.key
        assert rows[var.key].n == int(inside.sum())
    # invariant to a variable's scale and offset, odd in its sign
    a = np.linspace(0, 1, 50) ** 2
    b = np.sin(np.linspace(0, 3, 50))
    assert pearson(a, -3.0 * b + 7.0) == pytest.approx(-pearson(a, b), rel=1e-12)
    assert np.isnan(pearson(a, np.full(50, 2.0)))


def test_time_of_x_inverts_the_pmac_x_encoder(runs: dict[str, Any]) -> None:
    r = load_recording(runs["none"][0])
    pmac = r.require_run().logs["pmac"]
    inside = np.flatnonzero(pmac["in_groove"] > 0.5)
    k = inside[len(inside) // 2]
    x_mm = np.array([pmac["x_encoder_m"][k] * 1e3])
    # at a loop tick the inverse gives that tick's time (within the encoder's 1 nm steps at 100 mm/min)
    assert time_of_x(pmac, x_mm)[0] == pytest.approx(pmac["loop_t_s"][k], abs=2e-3)


def test_compare_overlays_recordings_and_report_dirs(runs: dict[str, Any], tmp_path: Path) -> None:
    rep = tmp_path / "rep-none"
    assert main(["report", str(runs["none"][0]), "-o", str(rep)]) == 0
    out = tmp_path / "cmp"
    assert main(["compare", str(rep), str(runs["deflection"][0]), str(runs["deflection"][0].parent /
                 "deflection-run-report"), "-o", str(out)]) == 0
    md = (out / "compare.md").read_text()
    assert (out / "profile.png").stat().st_size > 0 and (out / "error.png").stat().st_size > 0
    assert "linear-groove none" in md and "linear-groove deflection (deflection)" in md
    assert runs["none"][1]["profile_sha256"][:12] in md and runs["deflection"][1]["profile_sha256"][:12] in md
    assert "## Cross-correlation with the measured profile" in md


def test_profile_csv_round_trip(runs: dict[str, Any], tmp_path: Path) -> None:
    from bridge.experiments.reports import read_series_csv, write_series_csv
    from bridge.experiments.thesis_grooves import LINEAR_GROOVE, PROFILE_COLUMNS, run_data_of

    r = load_recording(runs["deflection"][0])
    d = run_data(r.rig, r.require_run())
    series = LINEAR_GROOVE.series(r.rig, r.require_run())
    assert series is not None
    write_series_csv(tmp_path / "p.csv", series)
    back: RunData = run_data_of(read_series_csv(tmp_path / "p.csv", PROFILE_COLUMNS))
    for name in ("x_mm", "desired_depth_um", "measured_depth_um", "error_um"):
        assert np.array_equal(getattr(back, name), getattr(d, name)), name


# --- bad input ------------------------------------------------------------------------------

def test_truncated_recording_is_refused_naming_what_is_missing(runs: dict[str, Any], tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    src = runs["none"][0]
    with src.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    first_log = min(a.offset for a in summary.attachment_indexes if a.name.startswith("logs/"))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(src.read_bytes()[: first_log - 50])
    assert main(["report", str(cut), "-o", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "warning" in err and "incomplete MCAP recording" in err and "recovered" in err
    assert f"{cut}: cannot report" in err and "logs of pmac" in err and "hilbridge decode" in err


def test_recording_missing_only_its_footer_still_reports(runs: dict[str, Any], tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    src = runs["none"][0]
    cut = tmp_path / "tail.mcap"
    cut.write_bytes(src.read_bytes()[:-30])
    assert main(["report", str(cut), "-o", str(tmp_path / "r")]) == 0
    err = capsys.readouterr().err
    assert "warning" in err and "incomplete" in err
    assert json.loads((tmp_path / "r" / "summary.json").read_text())["profile_sha256"] == \
        runs["none"][1]["profile_sha256"]
    assert "INCOMPLETE" in (tmp_path / "r" / "report.md").read_text()


def test_foreign_and_non_run_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"date Mon Jan 1 00:00:00 2024\nbase hex timestamps absolute\n")
    assert main(["report", str(junk)]) == 2
    err = capsys.readouterr().err
    assert "junk.mcap: not an MCAP file" in err and "ASC" in err
    trace = tmp_path / "trace.mcap"
    with McapRecorder(trace) as rec:
        rec.write_frame(can.Message(arbitration_id=0x10, data=b"\x01"))
    assert main(["report", str(trace)]) == 2
    assert "trace.mcap: not a hilbridge run recording" in capsys.readouterr().err
    assert main(["compare", str(tmp_path / "nope"), str(trace)]) == 2
    assert "nope: no such file or directory" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["compare", str(tmp_path / "empty")]) == 2
    assert "holds neither a series (profile.csv, section.csv, series.csv) nor summary.json" in capsys.readouterr().err
