"""A run that ends in a fault exits non-zero, says why on stderr, and still writes a strict-JSON summary."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from bridge.cli.main import main
from bridge.runtime.results import EXIT_FAULT, finite, json_text, run_faults


def _strict(path: Path) -> dict:
    """The summary, refusing NaN/Infinity (which json.loads would otherwise accept)."""
    def refuse(name: str) -> float:
        raise AssertionError(f"{path}: {name} in the summary")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_following_error_fault_exits_non_zero_with_the_fault_in_words(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "summary.json"
    rc = main(["run", "linear-groove", "--transport", "direct", "--duration", "0.5", "--quiet",
               "--set", "pmac.x.ferr_fatal_um=5", "--set", "pmac.x.ferr_warn_um=2", "--summary", str(out)])
    err = capsys.readouterr().err
    assert rc == EXIT_FAULT != 0
    assert "ended in a fault" in err and "x following error" in err and "fatal limit 5 um" in err
    summary = _strict(out)
    assert summary["faults"] == [line.strip() for line in err.splitlines()[1:] if line.strip()]
    assert summary["faults"][0].startswith("pmac: FAULT: x following error")
    # figures the short, faulted run cannot give are null, not NaN
    assert any(v is None for v in summary.values())


def test_failsafe_trip_exits_non_zero(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "summary.json"
    trip = math.nextafter(6.66, 7.0)  # just above M_st,max: the drive reports OVERLOAD
    rc = main(["run", "feed-drive-step", "--transport", "direct", "--quiet", "--tuning", "milling",
               "--set", f"feed_drive.paper_load_final_nm={trip!r}", "--summary", str(out)])
    err = capsys.readouterr().err
    assert rc == EXIT_FAULT
    assert "failsafe trip" in err and "OVERLOAD" in err
    summary = _strict(out)
    assert summary["stopped_by_failsafe"] and any("failsafe trip" in f for f in summary["faults"])


def test_a_clean_run_exits_zero_with_no_faults(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "summary.json"
    assert main(["run", "linear-groove", "--transport", "direct", "--duration", "0.2", "--quiet",
                 "--summary", str(out)]) == 0
    assert "fault" not in capsys.readouterr().err
    assert _strict(out)["faults"] == []


def test_summaries_hold_null_for_nan_and_plain_numbers_for_numpy() -> None:
    obj = {"a": float("nan"), "b": [np.float64("inf"), 1.5, np.int64(3)], "c": np.array([1.0, np.nan]),
           "d": (np.bool_(True), None, "x"), 4: -float("inf")}
    assert finite(obj) == {"a": None, "b": [None, 1.5, 3], "c": [1.0, None], "d": [True, None, "x"], "4": None}
    assert json.loads(json_text(obj))["b"] == [None, 1.5, 3]


def test_a_fault_is_told_once_by_its_origin() -> None:
    own = {"source": "pmac", "kind": "device", "text": "FAULT: x following error"}
    heard = {"source": "pmac", "kind": "frame", "text": "fatal fault FOLLOWING_ERROR (0x1001, detail 1) from pmac"}
    lost = {"source": "daq", "kind": "heartbeat", "text": "heartbeat of daq lost after 40.5 ms of silence"}
    stats = {"pmac": {"faults": [lost, own]}, "machine": {"faults": [heard]}, "daq": {"faults": []}}
    assert run_faults(stats) == ["pmac: heartbeat of daq lost after 40.5 ms of silence",
                                 "pmac: FAULT: x following error"]
    # a fault frame from a device that is not in the run (external) is the only account of it
    assert run_faults({"machine": {"faults": [heard]}}) == [f"machine: {heard['text']}"]
