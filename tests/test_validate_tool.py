"""tools/validate.py's verdicts over seeds: a target is met on the mean and on >= 80 % of the seeds."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def validate() -> ModuleType:
    spec = importlib.util.spec_from_file_location("validate_tool", REPO / "tools" / "validate.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["validate_tool"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def _results(values: list[float]) -> dict[int, dict[str, dict[str, object]]]:
    return {s + 1: {"run": {"summary": {"max_abs_error_um": v}}} for s, v in enumerate(values)}


def _row(validate: ModuleType) -> object:
    return validate.Row("error", "—", "< 10 µm", "cmd", ("run",),
                        lambda R: {"e": R["run"]["summary"]["max_abs_error_um"]}, lambda S: S.f("e", 1, "µm"),
                        lambda q: q["e"] < 10.0)


def test_met_needs_the_mean_and_eight_of_ten_seeds(validate: ModuleType) -> None:
    row = _row(validate)
    eight = validate.evaluate(row, _results([5.0] * 8 + [11.0, 12.0]))
    assert (eight.on_mean, eight.seeds_ok, eight.met) == (True, 8, True)
    seven = validate.evaluate(row, _results([5.0] * 7 + [11.0] * 3))
    assert (seven.on_mean, seven.seeds_ok, seven.met) == (True, 7, False)
    # eight seeds pass but two outliers pull the mean over the target: not met
    skewed = validate.evaluate(row, _results([9.0] * 8 + [40.0, 40.0]))
    assert (skewed.on_mean, skewed.seeds_ok, skewed.met) == (False, 8, False)


def test_spread_shows_mean_and_range(validate: ModuleType) -> None:
    v = validate.evaluate(_row(validate), _results([2.0, 3.0, 7.0]))
    assert v.spread.f("e", 1, "µm") == "4.0 (2.0–7.0) µm"
    assert validate.evaluate(_row(validate), _results([2.0])).spread.f("e", 1, "µm") == "2.0 µm"


def test_a_row_without_a_target_is_a_measurement(validate: ModuleType) -> None:
    row = validate.Row("x", "—", "", "cmd", ("run",), lambda R: {"e": 1.0}, lambda S: "1")
    v = validate.evaluate(row, _results([1.0, 2.0]))
    assert v.on_mean is None and v.met is None


def test_run_commands_are_what_a_user_types(validate: ModuleType) -> None:
    assert validate.RUNS["lin_pmaconly_iso"].command() == (
        "hilbridge run linear-groove --compensation pmac-only --set tool.radial_stiffness_n_per_m=1421000")
    assert validate.RUNS["lin_none_20krpm"].command() == (
        "hilbridge run linear-groove --duration 4 --set spindle.speed_rpm=20000 --set pmac.spindle_rpm=20000")


@pytest.mark.parametrize("name", ["lin_defl", "sine2_defl"])
def test_a_run_and_its_metrics_go_through_the_whole_pipeline(validate: ModuleType, name: str,
                                                             tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """run_one on a shortened run: the summary, every metric the rows read, and the cached JSON
    (a change in the analysis that breaks a metric fails here, not an hour into a validation)."""
    import dataclasses
    import json

    spec = dataclasses.replace(validate.RUNS[name], duration_s=5.0)
    monkeypatch.setitem(validate.RUNS, name, spec)
    r = validate.run_one(name, 1, str(tmp_path), "test", True)
    extra = r["extra"]
    for key in ("true_peak_n", "daq_captured_n", "pmac_filtered_n", "z_ferr_max_um", "correlation",
                "raw_grid_std_n", "x_max_error_mm"):
        assert key in extra, key
    assert 0.0 < extra["true_peak_n"] < 50.0 and extra["z_ferr_max_um"] >= 0.0
    assert json.loads((tmp_path / "s1" / f"{name}.json").read_text())["summary"]["max_abs_error_um"] > 0.0
    assert (tmp_path / "s1" / f"{name}.npz").exists()


def test_a_target_not_met_says_why_from_the_runs(validate: ModuleType, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every missed target gets a point under 'Targets not met': its reason, computed from the runs,
    or 'not diagnosed' when the row has none, never a traceback when a run it needs was left out."""
    res = _results([5.0] * 7 + [11.0] * 3)
    why = validate.Row("error", "—", "< 10 µm", "cmd", ("run",),
                       lambda R: {"e": R["run"]["summary"]["max_abs_error_um"]}, lambda S: S.f("e", 1, "µm"),
                       lambda q: q["e"] < 10.0,
                       lambda r: f"{validate._count(r, lambda R: R['run']['summary']['max_abs_error_um'] > 10, 'run')} "
                                 "are over")
    silent = validate.Row("silent", "—", "< 1 µm", "cmd", ("run",),
                          lambda R: {"e": R["run"]["summary"]["max_abs_error_um"]}, lambda S: "x",
                          lambda q: q["e"] < 1.0)
    needs_more = validate.Row("needs", "—", "< 1 µm", "cmd", ("run",),
                              lambda R: {"e": R["run"]["summary"]["max_abs_error_um"]}, lambda S: "x",
                              lambda q: q["e"] < 1.0, lambda r: str(r[1]["absent"]))
    met = validate.Row("fine", "—", "< 100 µm", "cmd", ("run",),
                       lambda R: {"e": R["run"]["summary"]["max_abs_error_um"]}, lambda S: "x",
                       lambda q: q["e"] < 100.0, lambda r: "never shown")
    monkeypatch.setattr(validate, "rows", lambda: [why, silent, needs_more, met])
    verdicts = {r.quantity: validate.evaluate(r, res) for r in validate.rows()}
    text = "\n".join(validate.not_met(res, verdicts))
    assert "*error* — met on the mean, 7 of 10 seeds meet it: 3 of 10 seeds are over" in text
    assert "*silent* — missed on the mean, 0 of 10 seeds meet it: not diagnosed." in text
    assert "*needs*" in text and "left out" in text
    assert "fine" not in text and "never shown" not in text
