"""Reports of runs: ``run --report``, ``hilbridge report FILE.mcap`` and ``hilbridge compare``.

Every experiment's report is made the same way, from its :class:`~bridge.experiments.contract.Experiment`:

* ``summary.json`` first (so nothing after it can lose the run's numbers);
* the experiment's series (``profile.csv``, ``section.csv``, ``series.csv``: what ``compare``
  overlays later, full float precision);
* its figures, each drawn on its own: one that fails is named in report.md and in a
  :class:`ReportWarning`, the others are still drawn;
* ``report.md``: the run's metrics rounded beside the source's values (thesis or paper), the
  figures, every setting that produced the run (experiment, options, presets, config file,
  ``--set``, seed, transport, software version and commit), then the experiment's own sections
  (e.g. the cross-correlation table of the grooves).

``hilbridge report run.mcap [-o DIR]`` writes that from a recording alone (no rerun), plus a
section on the recording. ``hilbridge compare RUN_A RUN_B … [-o DIR]`` overlays the series of
several runs (one figure set per family of experiments) and tabulates their summaries. A RUN is a
``.mcap`` recording, a ``hilbridge report`` / ``run --report`` directory, or a summary JSON file
(whose series come from the recording it names, when that exists).
"""

from __future__ import annotations

import csv
import json
import sys
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bridge.analysis.correlation import CorrelationFileError
from bridge.experiments.contract import CompareSource, Experiment, Figure, Series, Summary
from bridge.experiments.registry import EXPERIMENTS, experiment, load_recording
from bridge.provenance import software_text
from bridge.recording.format import RecordingError
from bridge.recording.mcap_io import McapFormatError
from bridge.recording.reader import Recording
from bridge.rig.config import Rig
from bridge.runtime.results import RunOutput
from firmware_sim.base import ParamError
from protocols.errors import HilbridgeError


class ReportError(HilbridgeError, ValueError):
    """A report or comparison cannot be made (names the file and what is missing)."""


class ReportWarning(UserWarning):
    """A part of a report could not be made (the rest was); the message says which and why."""


def _warn(msg: str) -> None:
    print(f"hilbridge: warning: {msg}", file=sys.stderr)


# --- series files -----------------------------------------------------------------------------

def write_series_csv(path: Path, series: Mapping[str, np.ndarray]) -> None:
    """Columns of equal length as CSV, a header of their names, floats at full precision (repr)."""
    names = list(series)
    cols = [np.asarray(series[n], dtype=np.float64) for n in names]
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for row in zip(*cols, strict=True):
            w.writerow([repr(float(v)) for v in row])


def read_series_csv(path: Path, required: Sequence[str] = ()) -> Series:
    """Inverse of :func:`write_series_csv`; ReportError naming the file unless it holds ``required``."""
    try:
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
    except OSError as exc:
        raise ReportError(f"{path}: cannot read: {exc.strerror}") from exc
    header = tuple(rows[0]) if rows else ()
    missing = [c for c in required if c not in header]
    if not rows or missing:
        raise ReportError(f"{path}: not a series of `hilbridge report` (expected the columns {', '.join(required)}; "
                          f"missing {', '.join(missing) or 'everything'})")
    try:
        data = np.array([[float(v) for v in r] for r in rows[1:]], dtype=np.float64).reshape(-1, len(header))
    except ValueError as exc:
        raise ReportError(f"{path}: a value is not a number ({exc})") from exc
    if len(data) < 2:
        raise ReportError(f"{path}: holds {len(data)} points; a series needs at least 2")
    return {name: data[:, i].copy() for i, name in enumerate(header)}


# --- report.md --------------------------------------------------------------------------------

def _draw(out_dir: Path, figures: Sequence[Figure]) -> tuple[list[Figure], list[str]]:
    """Draw each figure into ``out_dir``; (the ones drawn, 'file: error' of those that failed)."""
    drawn, failed = [], []
    for fig in figures:
        try:
            fig.draw(out_dir / fig.file)
            drawn.append(fig)
        except Exception as exc:  # any plotting failure costs that figure only; it is reported
            failed.append(f"{fig.file}: {type(exc).__name__}: {exc}")
            warnings.warn(f"{out_dir / fig.file} not drawn: {type(exc).__name__}: {exc}", ReportWarning,
                          stacklevel=2)
    return drawn, failed


def _cell(text: str) -> str:
    """Text for a Markdown table cell (a ``|`` would end the cell)."""
    return text.replace("|", "\\|")


def _value_text(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v)


def results_lines(exp: Experiment, summary: Mapping[str, Any]) -> list[str]:
    """The metrics table: each of the run's numbers, rounded, beside the source's value."""
    refs: dict[str, list[str]] = {}
    where: dict[str, list[str]] = {}
    for r in exp.references(summary):
        refs.setdefault(r.key, []).append(r.value)
        where.setdefault(r.key, []).append(r.where)
    lines = [f"| quantity | this run | {exp.source_kind} ({exp.source}) | where |", "|---|---:|---|---|"]
    for m in exp.metrics:
        if summary.get(m.key) is None and m.key not in refs:  # not this run's quantity (e.g. pmac-only's)
            continue
        lines.append(f"| {_cell(m.label)} (`{m.key}`) | {m.format(summary.get(m.key))} | "
                     f"{_cell('; '.join(refs.get(m.key, ['—'])))} | {_cell('; '.join(where.get(m.key, [''])))} |")
    st = summary.get("settings")
    if isinstance(st, Mapping) and st.get("duration_s") is not None:
        lines += ["", f"This run stopped after {st['duration_s']} s (`--duration`): the source's values are for the "
                  "whole experiment."]
    return lines


def settings_lines(exp: Experiment, summary: Mapping[str, Any]) -> list[str]:
    """Every setting that produced the run, and where each came from (the summary's ``settings``)."""
    st = summary.get("settings")
    sw = summary.get("software")
    lines = ["| setting | value | from |", "|---|---|---|", f"| experiment | `{exp.name}` | `hilbridge run {exp.name}` |"]
    if not isinstance(st, Mapping):
        lines.append("| (settings) | not recorded by the software that made this run | |")
        st = {}
    for opt, value in (st.get("options") or {}).items():
        lines.append(f"| {opt} | `{value}` | `--{opt}` |")
    for key, value in (st.get("option_values") or {}).items():
        lines.append(f"| `{key}` | `{_value_text(value)}` | the options |")
    for key, value in (st.get("presets") or {}).items():
        lines.append(f"| `{key}` | `{_value_text(value)}` | the experiment's preset |")
    config = st.get("config")
    if isinstance(config, Mapping):
        lines.append(f"| config file | `{config.get('file')}` | `--config` |")
        for key, value in (config.get("values") or {}).items():
            lines.append(f"| `{key}` | `{_value_text(value)}` | `--config` |")
    for key, value in (st.get("set") or {}).items():
        lines.append(f"| `{key}` | `{_value_text(value)}` | `--set` |")
    if st.get("duration_s") is not None:
        lines.append(f"| duration | `{st['duration_s']}` s | `--duration` |")
    seed = st.get("seed", summary.get("seed"))
    origin = st.get("seed_from", "")
    lines.append(f"| seed | `{seed}` | {f'`{origin}`' if origin.startswith('--') else origin} |")
    lines.append(f"| transport | `{summary.get('transport')}` | `--transport` |")
    if isinstance(sw, Mapping):
        lines.append(f"| software | hilbridge `{sw.get('version')}`, commit `{sw.get('commit')}` | |")
    lines += ["", "Every other parameter has its default: `hilbridge params --experiment "
              f"{exp.name}` lists them, `hilbridge config {exp.name} …` prints the whole rig as TOML."]
    return lines


def write_report(exp: Experiment, out_dir: Path, rig: Rig, out: RunOutput, summary: Summary,
                 recording: Recording | None = None) -> Path:
    """Write the report of one run into ``out_dir`` (module docstring); return report.md's path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    failed: list[str] = []
    try:
        series = exp.series(rig, out) if "note" not in summary else None
        if series is not None:
            write_series_csv(out_dir / exp.series_file, series)
    except Exception as exc:  # the series costs compare its overlay, nothing else
        failed.append(f"{exp.series_file}: {type(exc).__name__}: {exc}")
        warnings.warn(f"{out_dir / exp.series_file} not written: {exc}", ReportWarning, stacklevel=2)
    try:
        figures = exp.figures(rig, out, summary) if "external" not in summary else []
    except Exception as exc:  # the data for the figures could not be made: none is drawn
        figures = []
        failed.append(f"figures: {type(exc).__name__}: {exc}")
        warnings.warn(f"{out_dir}: no figures: {type(exc).__name__}: {exc}", ReportWarning, stacklevel=2)
    drawn, failed_figs = _draw(out_dir, figures)
    failed += failed_figs
    try:
        sections = exp.report_sections(out_dir, rig, out, summary)
    except Exception as exc:  # an extra table: the report stands without it
        sections = []
        failed.append(f"report sections: {type(exc).__name__}: {exc}")
        warnings.warn(f"{out_dir}: extra sections not made: {exc}", ReportWarning, stacklevel=2)
    md = [f"# {exp.title(summary)}", "", f"{exp.description}; {exp.source}. Made by {software_text()}.", ""]
    if "note" in summary:
        md += [f"**Note:** {summary['note']}.", ""]
    md += ["## Results", "", *results_lines(exp, summary), ""]
    if drawn:
        md += ["## Figures", ""]
        for fig in drawn:
            md += [f"![{fig.file}]({fig.file})", "", f"*{fig.caption}.*", ""]
    if failed:
        md += ["## Not made", "", *[f"* {f}" for f in failed], ""]
    md += ["## Settings", "", *settings_lines(exp, summary), ""]
    md += sections
    if recording is not None:
        meta = recording.metadata
        md += ["", "## Recording", "",
               f"From `{recording.path}` ({'complete' if recording.complete else 'INCOMPLETE: ' + recording.problem}); "
               f"status {recording.status}; {meta.get('result', {}).get('frames_recorded', '?')} frames; software "
               f"{meta.get('run', {}).get('software', '?')}."]
        if recording.missing:
            md.append(f"Missing from the file: {', '.join(recording.missing)}.")
    (out_dir / "report.md").write_text("\n".join(md).rstrip() + "\n")
    return out_dir / "report.md"


# --- hilbridge report -------------------------------------------------------------------------

def _load(path: Path) -> Recording:
    try:
        return load_recording(path)
    except (McapFormatError, RecordingError) as exc:
        raise ReportError(str(exc)) from exc


def _usable_run(rec: Recording) -> RunOutput:
    if not rec.complete:
        _warn(f"{rec.problem or rec.path}; reporting from what the file holds")
    if rec.run is None:
        raise ReportError(
            f"{rec.path}: cannot report: the recording has no {', '.join(rec.missing)} "
            f"(status: {rec.status}); the report needs every node's logs, written when the run ends. "
            f"The frames it holds can still be decoded: `hilbridge decode {rec.path}`")
    return rec.run


def report_recording(path: Path, out: Path | None = None) -> Path:
    """Write the report of recording ``path`` into ``out`` (default: FILE-report next to it); return report.md."""
    rec = _load(path)
    run = _usable_run(rec)
    out = out if out is not None else path.with_name(path.stem + "-report")
    exp = experiment(rec.experiment)
    summary = rec.summary
    if summary is None:
        _warn(f"{path}: no stored summary ({', '.join(rec.missing)}); recomputing it from the logs")
        summary = exp.summary_of(rec.rig, run)
    return write_report(exp, out, rec.rig, run, summary, recording=rec)


# --- hilbridge compare ------------------------------------------------------------------------

@dataclass
class RunEntry:
    """One RUN of ``hilbridge compare``: whatever could be found of it."""

    source: Path
    label: str = ""
    experiment: Experiment | None = None
    series: Series | None = None
    summary: dict[str, Any] | None = None
    found: CompareSource = field(default_factory=CompareSource)
    notes: list[str] = field(default_factory=list)


def _from_recording(path: Path, entry: RunEntry) -> None:
    rec = _load(path)
    run = _usable_run(rec)
    entry.experiment = experiment(rec.experiment)
    entry.series = entry.experiment.series(rec.rig, run)
    entry.summary = rec.summary if rec.summary is not None else entry.summary
    entry.found = CompareSource(entry.found.directory, rec)
    if entry.series is None:
        entry.notes.append("the run has nothing to overlay (e.g. no groove was cut)")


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


def _experiment_named(name: object, where: Path) -> Experiment:
    try:
        return experiment(str(name))
    except ParamError as exc:
        raise ReportError(f"{where}: {exc}") from None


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
        entry.experiment = _experiment_named(entry.summary["experiment"], summary_file)
    if path.is_dir():
        entry.found = CompareSource(path)
        exp = entry.experiment or EXPERIMENTS["linear-groove"]  # profile.csv alone: a groove's report
        if (path / exp.series_file).is_file():
            entry.experiment = exp
            entry.series = read_series_csv(path / exp.series_file, exp.series_columns)
            return entry
    recorded = (entry.summary or {}).get("recording")
    if isinstance(recorded, str):
        for candidate in (Path(recorded), base / Path(recorded).name):
            if candidate.is_file():
                _from_recording(candidate, entry)
                return entry
        entry.notes.append(f"its recording {recorded} was not found: summary only")
    elif entry.summary is None:
        raise ReportError(f"{path}: holds neither a series (profile.csv, section.csv, series.csv) nor summary.json "
                          "(make one with `hilbridge report FILE.mcap -o DIR` or `hilbridge run … --report DIR`)")
    else:
        entry.notes.append("no series file and no recording: summary only")
    return entry


def _labels(entries: list[RunEntry], given: list[str]) -> None:
    if given and len(given) != len(entries):
        raise ReportError(f"--label given {len(given)} times for {len(entries)} runs: give one per RUN or none")
    for i, e in enumerate(entries):
        if given:
            e.label = given[i]
            continue
        s = e.summary or {}
        keys = ("experiment", *(e.experiment.options if e.experiment is not None else ("compensation",)))
        e.label = " ".join(str(s[k]) for k in keys if s.get(k)) or e.source.stem
    seen: dict[str, int] = {}
    for e in entries:
        seen[e.label] = seen.get(e.label, 0) + 1
    for e in entries:
        if seen[e.label] > 1 and not given:
            e.label = f"{e.label} ({e.source.stem or e.source.name})"


def _families(entries: Sequence[RunEntry]) -> list[tuple[Experiment, list[RunEntry]]]:
    """The entries with a series, grouped by family of experiments (first appearance first)."""
    groups: list[tuple[Experiment, list[RunEntry]]] = []
    for e in entries:
        if e.series is None or e.experiment is None:
            continue
        for exp, members in groups:
            if exp.same_family(e.experiment):
                members.append(e)
                break
        else:
            groups.append((e.experiment, [e]))
    return groups


def compare_runs(specs: list[str], out: Path, labels: list[str] | None = None) -> Path:
    """Overlay ``specs`` (RUN arguments) into ``out``; return compare.md's path."""
    entries = [load_run(s) for s in specs]
    _labels(entries, labels or [])
    out.mkdir(parents=True, exist_ok=True)
    names = list(dict.fromkeys(str((e.summary or {}).get("experiment", e.experiment.name if e.experiment else "?"))
                               for e in entries))
    title = f"{' / '.join(names)}: {len(entries)} runs"
    md = [f"# Comparison: {title}", ""]
    groups = _families(entries)
    failed: list[str] = []
    for exp, members in groups:
        figs = exp.overlay([(e.label, e.series) for e in members if e.series is not None], title)
        if len(groups) > 1:  # one figure set per family: name the files after it
            figs = [Figure(f"{exp.name}-{f.file}", f.caption, f.draw) for f in figs]
        drawn, bad = _draw(out, figs)
        failed += bad
        md += [f"![{f.file}]({f.file})\n\n*{f.caption}: {', '.join(e.label for e in members)}.*\n" for f in drawn]
    if not groups:
        md += ["No run has a series to overlay (none is a recording or a `hilbridge report` directory): "
               "summaries only.", ""]
    if failed:
        md += ["## Not drawn", "", *[f"* {f}" for f in failed], ""]
    md += _summary_table(entries)
    for exp, members in groups:
        try:
            md += ["", *exp.compare_sections([(e.label, e.found) for e in members])]
        except CorrelationFileError as exc:
            raise ReportError(str(exc)) from None
    md += ["", "## Runs", ""]
    for e in entries:
        note = f" ({'; '.join(e.notes)})" if e.notes else ""
        md.append(f"* {e.label}: `{e.source}`{note}")
    (out / "compare.md").write_text("\n".join(md) + "\n")
    return out / "compare.md"


def _summary_table(entries: Sequence[RunEntry]) -> list[str]:
    """The summaries side by side: settings, then every metric of the runs' experiments (rounded)."""
    exps = list(dict.fromkeys(e.experiment for e in entries if e.experiment is not None))
    head = ["experiment", *dict.fromkeys(o for x in exps for o in x.options), "seed", "transport"]
    metrics = list({m.key: m for x in exps for m in x.metrics}.values())
    md = ["| | " + " | ".join(e.label for e in entries) + " |", "|---|" + "---:|" * len(entries)]
    for key in head:
        vals = [(e.summary or {}).get(key) for e in entries]
        if any(v is not None for v in vals):
            md.append(f"| `{key}` | " + " | ".join("" if v is None else str(v) for v in vals) + " |")
    for m in metrics:
        vals = [(e.summary or {}).get(m.key) for e in entries]
        if any(v is not None for v in vals):
            md.append(f"| {_cell(m.label)} | " + " | ".join("" if v is None else m.format(v) for v in vals) + " |")
    for key in ("sim_time_s", "profile_sha256"):
        vals = [(e.summary or {}).get(key) for e in entries]
        if any(v is not None for v in vals):
            cells = [("" if v is None else f"`{str(v)[:12]}`" if key == "profile_sha256" else f"{float(v):.3f}")
                     for v in vals]
            md.append(f"| `{key}` | " + " | ".join(cells) + " |")
    return md


__all__ = ["ReportError", "ReportWarning", "RunEntry", "compare_runs", "load_run",
           "read_series_csv", "report_recording", "write_report", "write_series_csv"]
