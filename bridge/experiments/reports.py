"""``hilbridge report`` (a run's report from its recording) and ``hilbridge compare`` (overlay runs).

Both work from files alone, no rerun:

* ``hilbridge report run.mcap [-o DIR]`` reads a run recording (:mod:`bridge.recording.recorder`),
  writes the plots and ``report.md`` of :func:`bridge.analysis.report.write_report`, the
  cross-correlation table of every logged variable with the measured profile
  (:mod:`bridge.analysis.correlation`, Tables 4/5 style) as ``correlation.csv`` and a section of
  ``report.md``, and ``profile.csv`` (the profile and error along x) so the directory
  can be compared later;
* ``hilbridge compare RUN_A RUN_B … [-o DIR]`` overlays the profiles and errors of several
  runs (Fig. 24–28 style) and tabulates their summaries and correlations. A RUN is a
  ``.mcap`` recording, a directory written by ``hilbridge report`` (``profile.csv``,
  ``summary.json``), a ``hilbridge run --report`` directory or a ``--summary`` JSON file
  (profiles come from the recording its summary names, when it exists).
"""

from __future__ import annotations

import csv
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bridge.runtime.results import json_text
from protocols.errors import HilbridgeError

PROFILE_COLUMNS = ("x_mm", "desired_depth_um", "measured_depth_um", "error_um", "encoder_depth_um",
                   "measured_deflection_um")
#: Summary entries ``hilbridge compare`` tabulates, in order.
COMPARE_KEYS = ("experiment", "compensation", "seed", "transport", "max_abs_error_um", "rms_error_um",
                "max_desired_depth_um", "max_measured_depth_um", "max_predicted_deflection_um",
                "max_measured_deflection_um", "multiplication_factor", "force_peak_to_mean", "sim_time_s",
                "profile_sha256")


class ReportError(HilbridgeError, ValueError):
    """A report or comparison cannot be made (names the file and what is missing)."""


# --- profile.csv ----------------------------------------------------------------------------

def _warn(msg: str) -> None:
    print(f"hilbridge: warning: {msg}", file=sys.stderr)


def write_profile_csv(path: Path, d: Any) -> None:
    """The profile and error along x of a :class:`~bridge.analysis.groove.RunData` (full float precision)."""
    cols = [np.asarray(getattr(d, c), dtype=np.float64) for c in PROFILE_COLUMNS]
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(PROFILE_COLUMNS)
        for row in zip(*cols, strict=True):
            w.writerow([repr(float(v)) for v in row])


def read_profile_csv(path: Path) -> Any:
    """Inverse of :func:`write_profile_csv` (a RunData without forces or bus load)."""
    from bridge.analysis.groove import RunData

    try:
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
    except OSError as exc:
        raise ReportError(f"{path}: cannot read: {exc.strerror}") from exc
    if not rows or tuple(rows[0]) != PROFILE_COLUMNS:
        raise ReportError(f"{path}: not a profile.csv of `hilbridge report` (expected the header "
                          f"{','.join(PROFILE_COLUMNS)})")
    try:
        data = np.array([[float(v) for v in r] for r in rows[1:]], dtype=np.float64).reshape(-1, len(PROFILE_COLUMNS))
    except ValueError as exc:
        raise ReportError(f"{path}: a value is not a number ({exc})") from exc
    if len(data) < 2:
        raise ReportError(f"{path}: holds {len(data)} points; a profile needs at least 2")
    cols = {name: data[:, i].copy() for i, name in enumerate(PROFILE_COLUMNS)}
    return RunData(cols["x_mm"], cols["desired_depth_um"], cols["measured_depth_um"], cols["error_um"],
                   cols["encoder_depth_um"], cols["measured_deflection_um"])


# --- hilbridge report -------------------------------------------------------------------------

def _load(path: Path) -> Any:
    from bridge.experiments.registry import load_recording
    from bridge.recording.format import RecordingError
    from bridge.recording.mcap_io import McapFormatError

    try:
        return load_recording(path)
    except (McapFormatError, RecordingError) as exc:
        raise ReportError(str(exc)) from exc


def _usable_run(rec: Any) -> Any:
    if not rec.complete:
        _warn(f"{rec.problem or rec.path}; reporting from what the file holds")
    if rec.run is None:
        raise ReportError(
            f"{rec.path}: cannot report: the recording has no {', '.join(rec.missing)} "
            f"(status: {rec.status}); the report needs every node's logs, written when the run ends. "
            f"The frames it holds can still be decoded: `hilbridge decode {rec.path}`")
    return rec.run


def report_recording(path: Path, out: Path | None = None) -> Path:
    """Write the report of recording ``path`` into ``out``; return report.md's path."""
    from bridge.analysis.correlation import (
        correlation_csv,
        correlation_markdown,
        cross_correlation_table,
    )
    from bridge.analysis.groove import run_data
    from bridge.analysis.report import write_report
    from bridge.experiments.registry import EXPERIMENTS
    from bridge.experiments.run import summarize_any

    rec = _load(path)
    run = _usable_run(rec)
    out = out if out is not None else path.with_name(path.stem + "-report")
    exp = EXPERIMENTS[rec.experiment]
    summary = rec.summary
    if summary is None:
        _warn(f"{path}: no stored summary ({', '.join(rec.missing)}); recomputing it from the logs")
        summary = summarize_any(exp, rec.rig, run)
    if exp.kind != "groove":
        out.mkdir(parents=True, exist_ok=True)
        (out / "summary.json").write_text(json_text(summary) + "\n")
        md = [f"# {rec.experiment}", "", "| quantity | value |", "|---|---|"]
        md += [f"| `{k}` | {v} |" for k, v in summary.items() if not isinstance(v, dict | list)]
        (out / "report.md").write_text("\n".join(md) + "\n")
        return out / "report.md"
    report_md = write_report(out, exp, rec.rig, run, summary)
    d = run_data(rec.rig, run)
    write_profile_csv(out / "profile.csv", d)
    rows = cross_correlation_table(rec.rig, d, run.logs)
    (out / "correlation.csv").write_text(correlation_csv(rows))
    lines = ["", "## Cross-correlation with the measured profile", "",
             "Pearson r of each variable, put on the profile's x grid through the PMAC's x encoder, with "
             "the measured surface height z(x) (negative in the groove); see `bridge/analysis/correlation.py`.", "",
             correlation_markdown(rows), "## Recording", "",
             f"From `{path}` ({'complete' if rec.complete else 'INCOMPLETE: ' + rec.problem}); status "
             f"{rec.status}; {rec.metadata.get('result', {}).get('frames_recorded', '?')} frames; software "
             f"{rec.metadata.get('run', {}).get('software', '?')}."]
    if rec.missing:
        lines.append(f"Missing from the file: {', '.join(rec.missing)}.")
    with report_md.open("a") as fh:
        fh.write("\n".join(lines) + "\n")
    return report_md


# --- hilbridge compare ------------------------------------------------------------------------

@dataclass
class RunEntry:
    """One RUN of ``hilbridge compare``: whatever could be found of it."""

    source: Path
    label: str = ""
    data: Any = None  # RunData (profile along x) if available
    summary: dict[str, Any] | None = None
    correlation: list[Any] | None = None
    notes: list[str] = field(default_factory=list)


def _from_recording(path: Path, entry: RunEntry) -> None:
    from bridge.analysis.correlation import cross_correlation_table
    from bridge.analysis.groove import run_data
    from bridge.experiments.registry import EXPERIMENTS

    rec = _load(path)
    run = _usable_run(rec)
    if EXPERIMENTS[rec.experiment].kind != "groove":
        raise ReportError(f"{path}: a {rec.experiment} run has no groove profile to compare")
    entry.data = run_data(rec.rig, run)
    entry.summary = rec.summary if rec.summary is not None else entry.summary
    entry.correlation = cross_correlation_table(rec.rig, entry.data, run.logs)


def _read_summary(path: Path) -> dict[str, Any]:
    try:
        obj = json.loads(path.read_text())
    except OSError as exc:
        raise ReportError(f"{path}: cannot read: {exc.strerror}") from exc
    except ValueError as exc:
        raise ReportError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(obj, dict) or "experiment" not in obj:
        raise ReportError(f"{path}: not a run summary (a JSON object with an 'experiment' key)")
    return obj


def load_run(spec: str) -> RunEntry:
    """Resolve one RUN argument of ``hilbridge compare``."""
    path = Path(spec)
    entry = RunEntry(path)
    if not path.exists():
        raise ReportError(f"{path}: no such file or directory (a RUN is a .mcap recording, a report directory "
                          "or a summary JSON)")
    if path.is_file() and path.suffix.lower() != ".json":
        _from_recording(path, entry)
        return entry
    base = path if path.is_dir() else path.parent
    summary_file = path / "summary.json" if path.is_dir() else path
    if summary_file.is_file():
        entry.summary = _read_summary(summary_file)
    if path.is_dir() and (path / "profile.csv").is_file():
        entry.data = read_profile_csv(path / "profile.csv")
        if (path / "correlation.csv").is_file():
            entry.correlation = _read_correlation_csv(path / "correlation.csv")
        return entry
    recorded = (entry.summary or {}).get("recording")
    if isinstance(recorded, str):
        for candidate in (Path(recorded), base / Path(recorded).name):
            if candidate.is_file():
                _from_recording(candidate, entry)
                return entry
        entry.notes.append(f"its recording {recorded} was not found: no profile")
    elif entry.summary is None:
        raise ReportError(f"{path}: holds neither profile.csv nor summary.json (make one with "
                          "`hilbridge report FILE.mcap -o DIR` or `hilbridge run … --report DIR`)")
    else:
        entry.notes.append("no profile.csv and no recording: summary only")
    return entry


def _read_correlation_csv(path: Path) -> list[Any]:
    from bridge.analysis.correlation import CorrelationRow

    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    try:
        return [CorrelationRow(r["key"], r["variable"], float(r["r"]), int(r["points"]), r["note"]) for r in rows]
    except (KeyError, ValueError) as exc:
        raise ReportError(f"{path}: not a correlation.csv of `hilbridge report` ({exc!r})") from exc


def _labels(entries: list[RunEntry], given: list[str]) -> None:
    if given and len(given) != len(entries):
        raise ReportError(f"--label given {len(given)} times for {len(entries)} runs: give one per RUN or none")
    for i, e in enumerate(entries):
        if given:
            e.label = given[i]
            continue
        s = e.summary or {}
        e.label = " ".join(str(s[k]) for k in ("experiment", "compensation") if s.get(k)) or e.source.stem
    seen: dict[str, int] = {}
    for e in entries:
        seen[e.label] = seen.get(e.label, 0) + 1
    for e in entries:
        if seen[e.label] > 1 and not given:
            e.label = f"{e.label} ({e.source.stem or e.source.name})"


def compare_runs(specs: list[str], out: Path, labels: list[str] | None = None) -> Path:
    """Overlay ``specs`` (RUN arguments) into ``out``; return compare.md's path."""
    from bridge.analysis.report import plot_errors, plot_profiles

    entries = [load_run(s) for s in specs]
    _labels(entries, labels or [])
    out.mkdir(parents=True, exist_ok=True)
    with_data = [(e.label, e.data) for e in entries if e.data is not None]
    names = sorted({str((e.summary or {}).get("experiment", "?")) for e in entries})
    title = f"{' / '.join(names)}: {len(entries)} runs"
    md = [f"# Comparison: {title}", ""]
    if with_data:
        plot_profiles(out / "profile.png", with_data, title)
        plot_errors(out / "error.png", with_data, title)
        md += ["![profile](profile.png)", "", "![error](error.png)", ""]
    else:
        md += ["No run has a profile along x (none is a recording or a `hilbridge report` directory): "
               "summaries only.", ""]
    md += ["| | " + " | ".join(e.label for e in entries) + " |", "|---|" + "---:|" * len(entries)]
    for key in COMPARE_KEYS:
        vals = [(e.summary or {}).get(key) for e in entries]
        if all(v is None for v in vals):
            continue
        md.append(f"| `{key}` | " + " | ".join(_cell(v, key) for v in vals) + " |")
    corr = [e for e in entries if e.correlation]
    if corr:
        md += ["", "## Cross-correlation with the measured profile", "",
               "| variable | " + " | ".join(e.label for e in corr) + " |", "|---|" + "---:|" * len(corr)]
        for i, row in enumerate(corr[0].correlation or []):
            cells = []
            for e in corr:
                rr = (e.correlation or [])[i] if i < len(e.correlation or []) else None
                cells.append(f"{rr.r:.4f}" if rr is not None and np.isfinite(rr.r) else "n/a")
            md.append(f"| {row.label} | " + " | ".join(cells) + " |")
    md += ["", "## Runs", ""]
    for e in entries:
        note = f" ({'; '.join(e.notes)})" if e.notes else ""
        md.append(f"* {e.label}: `{e.source}`{note}")
    (out / "compare.md").write_text("\n".join(md) + "\n")
    return out / "compare.md"


def _cell(v: Any, key: str) -> str:
    if v is None:
        return ""
    if key == "profile_sha256":
        return f"`{str(v)[:12]}`"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
