"""Every experiment in every command: the contract, reports of every family, compare, sweep metrics."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bridge.analysis.feed_drive import max_following_error_um, oscillation_rms
from bridge.cli.main import main
from bridge.experiments import feed_drive as fd
from bridge.experiments.contract import Experiment, Figure
from bridge.experiments.registry import EXPERIMENTS, experiment_rig
from bridge.experiments.run import run_experiment
from bridge.sweep.runner import SweepError, check_metrics
from bridge.transports.busmap import Transport
from firmware_sim.trajectory import Phase

#: A hemisphere small enough for a test: one 0.6 mm contour at 600 mm/min (tests/test_cascade.py's).
SMALL_HEMISPHERE = {"pmac.hemisphere_radius_mm": 0.6, "pmac.hemisphere_z_step_mm": 0.1,
                    "pmac.hemisphere_contours": 1, "pmac.feed_mm_per_min": 600.0, "pmac.settle_s": 0.05}


@pytest.mark.parametrize("exp", list(EXPERIMENTS.values()), ids=list(EXPERIMENTS))
def test_every_experiment_fulfils_the_contract(exp: Experiment) -> None:
    assert isinstance(exp, Experiment)
    rig = experiment_rig(exp.name)
    assert rig.spec is exp.spec and rig.experiment == exp.name
    assert exp.duration_s(rig.params) > 0
    keys = [m.key for m in exp.metrics]
    assert len(set(keys)) == len(keys) and set(exp.default_metrics) <= set(keys)
    assert set(exp.needs_logs) <= set(exp.spec.devices)
    for opt, key in exp.options.items():
        assert key in rig.params.decls, (opt, key)
    for ref in exp.references({"compensation": "pmac-only", "tuning": "milling", "tool": "3.0mm"}):
        assert ref.key in keys and ref.value and ref.where


@pytest.fixture(scope="module")
def feed_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    d = tmp_path_factory.mktemp("feed")
    runs = {}
    for tuning in ("milling", "forming"):
        runs[tuning] = run_experiment("feed-drive-step", tuning=tuning, transport="virtual", duration_s=0.7,
                                      record=d / f"{tuning}.mcap", report_dir=d / f"{tuning}-report",
                                      summary_path=d / f"{tuning}.json")
    return runs


def test_feed_drive_step_report_has_the_paper_figures_and_values(feed_runs: dict[str, Any]) -> None:
    run = feed_runs["milling"]
    rep = run.report.parent
    for name in ("positioning_error.png", "velocity.png", "load.png", "series.csv", "summary.json"):
        assert (rep / name).stat().st_size > 500, name
    md = run.report.read_text()
    assert md.startswith("# feed-drive-step — tuning: milling")
    assert "| paper (Tera et al. 2014) |" in md and "4× smaller with the milling tuning" in md
    # rounded, with the unit, beside the paper
    s = run.summary
    assert f"| {s['max_following_error_um']:.1f} µm |" in md
    assert "| tuning | `milling` | `--tuning` |" in md and "| duration | `0.7` s | `--duration` |" in md
    assert json.loads((rep.parent / "milling.json").read_text())["report"] == str(run.report)


def test_feed_drive_legends_use_the_summary_s_own_functions(feed_runs: dict[str, Any]) -> None:
    run = feed_runs["forming"]
    s = fd.step_series(run.rig.params, run.logs["pmac"], run.logs["feed_drive"])
    assert max_following_error_um(s["error_um"], s["phase"]) == run.summary["max_following_error_um"]
    cruise = s["phase"] == Phase.CRUISE
    assert oscillation_rms(s["vel_mm_per_min"], s["t_s"], cruise) == run.summary["velocity_oscillation_mm_per_min"]


def test_report_and_compare_of_feed_drive_recordings(feed_runs: dict[str, Any], tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    mcap = feed_runs["forming"].summary["recording"]
    assert main(["report", mcap, "-o", str(tmp_path / "rep")]) == 0
    assert (tmp_path / "rep" / "positioning_error.png").stat().st_size > 500
    assert "## Recording" in (tmp_path / "rep" / "report.md").read_text()
    out = tmp_path / "cmp"
    assert main(["compare", feed_runs["milling"].summary["recording"], str(tmp_path / "rep"), "-o", str(out)]) == 0
    md = (out / "compare.md").read_text()
    assert (out / "positioning_error.png").stat().st_size > 500 and (out / "velocity.png").exists()
    assert "feed-drive-step milling" in md and "feed-drive-step forming" in md
    ratio = feed_runs["forming"].summary["max_following_error_um"] / feed_runs["milling"].summary["max_following_error_um"]
    assert ratio > 3  # the forming tuning's error is the larger one (docs/validation-feed-drive.md)


def test_forming_hemisphere_report(tmp_path: Path) -> None:
    run = run_experiment("forming-hemisphere", tuning="forming", transport="virtual", settings=SMALL_HEMISPHERE,
                         report_dir=tmp_path / "rep")
    assert (tmp_path / "rep" / "hemisphere.png").stat().st_size > 500
    assert math.isfinite(run.summary["mean_speed_oscillation_mm_per_min"])
    md = run.report.read_text() if run.report else ""
    assert "# forming-hemisphere — tuning: forming" in md and "parts formed with it are smoother" in md


def test_a_figure_that_fails_costs_that_figure_only(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    exp = EXPERIMENTS["feed-drive-step"]
    real = type(exp).figures

    def broken(self: Experiment, rig: Any, out: Any, summary: Any) -> list[Figure]:
        def fail(path: Path) -> None:
            raise KeyError("machine")
        return [Figure("broken.png", "a figure that fails", fail), *real(self, rig, out, summary)]  # type: ignore[arg-type]

    monkeypatch.setattr(type(exp), "figures", broken)
    rc = main(["run", "feed-drive-step", "--transport", "virtual", "--duration", "0.3", "--quiet",
               "--summary", str(tmp_path / "s.json"), "--report", str(tmp_path / "rep")])
    assert rc == 0
    captured = capsys.readouterr()
    assert "warning" in captured.err and "broken.png not drawn: KeyError" in captured.err
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["experiment"] == "feed-drive-step" and "max_following_error_um" in s
    assert json.loads(captured.out)["profile_sha256"] == s["profile_sha256"]
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "## Not made" in md and "broken.png: KeyError" in md
    assert (tmp_path / "rep" / "positioning_error.png").exists()


def test_sweep_metrics_default_per_experiment_and_misspellings_are_refused() -> None:
    assert check_metrics("feed-drive-step", None) == EXPERIMENTS["feed-drive-step"].default_metrics
    assert "max_following_error_um" in check_metrics("feed-drive-step", [])
    assert check_metrics("linear-groove", ["rms_error_um", "run_wall_time_s"]) == ("rms_error_um", "run_wall_time_s")
    with pytest.raises(SweepError, match=r"--metric 'max_folowing_error_um'.*did you mean max_following_error_um"):
        check_metrics("feed-drive-step", ["max_folowing_error_um"])


def test_sweep_of_feed_drive_step_draws_its_default_metrics(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["sweep", "feed-drive-step", "--grid", "pmac.tuning=milling,forming", "--duration", "0.6",
               "--workers", "2", "--out", str(tmp_path / "sw"), "--quiet"])
    assert rc == 0, capsys.readouterr().err
    names = {p.name for p in (tmp_path / "sw" / "plots").glob("*.png")}
    assert "max_following_error_um-vs-pmac.tuning.png" in names
    assert "velocity_oscillation_mm_per_min-vs-pmac.tuning.png" in names
    assert main(["sweep", "feed-drive-step", "--grid", "pmac.tuning=milling", "--metric", "overshot_um",
                 "--out", str(tmp_path / "bad"), "--quiet"]) == 2
    assert "did you mean overshoot_um" in capsys.readouterr().err


def test_large_groove_report_titles_and_source_values(tmp_path: Path) -> None:
    run = run_experiment("large-groove", tool="0.8mm", compensation="none", transport=Transport.VIRTUAL,
                         duration_s=0.5, report_dir=tmp_path / "rep")
    md = run.report.read_text() if run.report else ""
    assert md.startswith("# large-groove — tool: 0.8mm, compensation: none")
    assert "| 1.60 mm | 1.6 mm | Fig. 57 (finish pass) |" in md and "numbers are lost" in md
    assert (tmp_path / "rep" / "section.csv").stat().st_size > 100
    section = np.loadtxt(tmp_path / "rep" / "section.csv", delimiter=",", skiprows=1)
    assert section.shape[1] == 4
