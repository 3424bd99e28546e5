"""The thesis's grooves (Hood 2003, §5.2–5.3): the linear slot and the two modified sines.

``hilbridge run linear-groove|sine-groove-1|sine-groove-2 --compensation none|depth|deflection|pmac-only|depth-pmac``.
The summary's keys are those of :func:`bridge.analysis.groove.summarize` (docs/validation.md);
its figures are the thesis's: the profile along x (Fig. 24/26/29/32), the profile error
(Fig. 25/28/31/34), the DAQ's force chain (Fig. 27/38 over the run, Fig. 15/41 in detail) and the
bus load. report.md adds the cross-correlation of every logged variable with the measured
profile beside Tables 4 and 5.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bridge.analysis import groove
from bridge.analysis.correlation import (
    CorrelationRow,
    correlation_csv,
    correlation_markdown,
    cross_correlation_table,
    read_correlation_csv,
)
from bridge.experiments.contract import (
    CompareSource,
    Compensation,
    Experiment,
    Figure,
    Metric,
    Options,
    Presets,
    Reference,
    Series,
    Summary,
)
from bridge.rig.config import Rig
from bridge.rig.specs import THESIS_RIG
from bridge.runtime.results import RunOutput
from firmware_sim.base import ParamError, Params, ParamValue
from firmware_sim.pmac import program_duration_s
from protocols.busload import bus_loads

SOURCE = "Hood 2003"

#: Columns of profile.csv (the profile and error along x, full float precision).
PROFILE_COLUMNS = ("x_mm", "desired_depth_um", "measured_depth_um", "error_um", "encoder_depth_um",
                   "measured_deflection_um")

#: Table 4 (uncompensated) and Table 5 (compensated) of the thesis: Pearson r of each variable
#: with the measured profile (keys of :data:`bridge.analysis.correlation.VARIABLES`).
TABLE_4: Mapping[str, float] = {
    "unfiltered_force": -0.4808, "filtered_force": -0.5134, "captured_max_force": -0.8634,
    "pmac_filtered_deflection": -0.9693, "z_encoder": -0.9989, "p_error": 0.1881, "i_error": -0.2892,
    "d_error": 0.0612, "servo_voltage": 0.0499, "surface_before": -0.2097,
}
TABLE_5: Mapping[str, float] = {
    "unfiltered_force": -0.4623, "filtered_force": -0.4936, "captured_max_force": -0.8569,
    "pmac_filtered_deflection": -0.9707, "z_encoder": -0.9989, "p_error": 0.183, "i_error": -0.3003,
    "d_error": 0.0415, "servo_voltage": 0.0235, "surface_before": -0.2299,
}

METRICS = (
    Metric("max_abs_error_um", f"max |profile error| (ends ±{groove.END_MARGIN_MM:g} mm left out)", "µm", 2),
    Metric("rms_error_um", "rms profile error (same window)", "µm", 2),
    Metric("max_desired_depth_um", "max desired depth", "µm", 1),
    Metric("max_measured_depth_um", "max measured depth", "µm", 1),
    Metric("max_predicted_deflection_um", "max predicted deflection", "µm", 2),
    Metric("max_measured_deflection_um", "max measured deflection (encoder − measured depth)", "µm", 2),
    Metric("multiplication_factor", "multiplication factor (measured / predicted deflection)", "", 2),
    Metric("force_peak_to_mean", "peak-to-mean of the true F_z (deepest tenth)", "", 2),
)

#: (experiment, compensation or None for any) -> the thesis's values.
_REFERENCES: dict[tuple[str, str | None], tuple[Reference, ...]] = {
    ("linear-groove", None): (Reference("max_desired_depth_um", "~80 µm", "§5.2, Fig. 24/26 axes"),),
    ("linear-groove", "pmac-only"): (
        Reference("max_predicted_deflection_um", "9.23 µm", "§5.2.1, Fig. 23"),
        Reference("max_measured_deflection_um", "26.86 µm", "§5.2.1"),
        Reference("multiplication_factor", "2.90", "§5.2.1"),
    ),
    ("linear-groove", "none"): (Reference("max_abs_error_um", "~25–27 µm", "Fig. 28, uncompensated"),),
    ("linear-groove", "deflection"): (
        Reference("max_abs_error_um", "a few µm (uncompensated ~25 µm)", "§5.2.2, Fig. 28"),),
    ("linear-groove", "depth"): (
        Reference("max_abs_error_um", "8 µm, uncompensated 14 µm (43 % less), in the one acceptable run "
                  "of ~35", "§5.2.2, Fig. 25"),),
    ("sine-groove-1", "deflection"): (
        Reference("max_abs_error_um", "larger than the linear slot's (filter lag τ = 0.13 s, z transients)",
                  "§5.3.1, Fig. 31; §5.6"),),
    ("sine-groove-2", None): (Reference("max_desired_depth_um", "80 µm", "§5.3.2"),),
    ("sine-groove-2", "deflection"): (
        Reference("max_abs_error_um", "larger than the linear slot's (filter lag τ = 0.13 s, z transients)",
                  "§5.3.2, Fig. 34; §5.6"),),
}


class ThesisGroove(Experiment):
    """A groove of the thesis rig, cut by one of the PMAC's catalogue programs."""

    spec = THESIS_RIG
    source = SOURCE
    source_kind = "thesis"
    options: Mapping[str, str] = {"compensation": "pmac.compensation"}
    metrics = METRICS
    default_metrics = ("max_abs_error_um", "rms_error_um", "max_measured_deflection_um",
                       "max_predicted_deflection_um", "force_peak_to_mean", "multiplication_factor")
    needs_logs = ("pmac", "machine")
    series_file = "profile.csv"
    series_columns = PROFILE_COLUMNS

    def __init__(self, name: str, program: str, description: str) -> None:
        self.name = name
        self.program = program
        self.description = description
        self._cached: tuple[RunOutput, groove.RunData] | None = None

    def presets(self, options: Options, sets: Mapping[str, ParamValue]) -> Presets:
        explicit: dict[str, ParamValue] = {}
        if options.compensation is not None:
            try:
                explicit["pmac.compensation"] = Compensation(options.compensation).value
            except ValueError:
                raise ParamError(f"--compensation {options.compensation!r} is not one of "
                                 f"{', '.join(c.value for c in Compensation)}") from None
        return Presets({"pmac.program": self.program}, explicit)

    def duration_s(self, params: Params) -> float:
        return program_duration_s(params)

    def _data(self, rig: Rig, out: RunOutput) -> groove.RunData:
        """The run's :class:`~bridge.analysis.groove.RunData` (kept for the last run: the
        profilometer pass is the costly part, and the summary, figures and tables share it)."""
        if self._cached is None or self._cached[0] is not out:
            self._cached = (out, groove.run_data(rig, out))
        return self._cached[1]

    def summarize(self, rig: Rig, out: RunOutput) -> Summary:
        try:
            return groove.summarize(self, rig, out, self._data(rig, out))
        except groove.NoGroove:
            # e.g. pmac.program=touch-off: the run is fine, there is just no profile to judge
            return {"experiment": self.name, "program": str(rig.params["pmac.program"]),
                    "compensation": str(rig.params["pmac.compensation"]), "transport": out.transport.value,
                    "seed": int(rig.params["run.seed"]), "sim_time_s": out.sim_time_s,
                    "wall_time_s": out.wall_time_s,
                    "note": "the program cut no groove: no profile summary and no profile figures",
                    "events": [f"{t:.4f} s {text}" for t, text in out.stats["pmac"].get("notes", [])]}

    def references(self, summary: Mapping[str, Any]) -> tuple[Reference, ...]:
        comp = summary.get("compensation")
        return (*_REFERENCES.get((self.name, None), ()),
                *(_REFERENCES.get((self.name, str(comp)), ()) if comp is not None else ()))

    def figures(self, rig: Rig, out: RunOutput, summary: Mapping[str, Any]) -> list[Figure]:
        # the plots import matplotlib (~1 s), which a node process or a run without a report never needs
        from bridge.analysis import report as plots

        if "profile_sha256" not in summary:  # no groove: nothing along x to draw
            return []
        d = self._data(rig, out)
        title = self.title(summary)
        runs = [(str(summary.get("compensation", "run")), d)]
        figs = [
            Figure("profile.png", "Desired and measured profile along x (Fig. 24/26 style)",
                   lambda p: plots.plot_profiles(p, runs, title)),
            Figure("error.png", "Profile error along x (Fig. 25/28 style); the legend's numbers are the "
                   "summary's", lambda p: plots.plot_errors(p, runs, title)),
        ]
        if d.forces:
            mid = float(summary.get("sim_time_s", 1.0)) * 0.75
            figs += [Figure("forces.png", "The DAQ's force chain over the run (Fig. 27/38 style)",
                            lambda p: plots.plot_forces(p, d, title)),
                     Figure("forces_detail.png", "The DAQ's force chain over 30 ms (Fig. 15/41 style)",
                            lambda p: plots.plot_forces(p, d, title, window_s=(mid, mid + 0.03)))]
        if d.bus_load:
            ceilings = {b.name: b.ceiling for b in rig.harness.buses}
            figs.append(Figure("busload.png", f"Load of every bus per {1e3 * d.bus_load_window_s:g} ms window "
                                            "(dotted: ceiling)",
                               lambda p: plots.plot_busload(p, d, ceilings)))
        return figs

    def series(self, rig: Rig, out: RunOutput) -> Series | None:
        try:
            d = self._data(rig, out)
        except groove.NoGroove:
            return None
        return {c: np.asarray(getattr(d, c), dtype=np.float64) for c in PROFILE_COLUMNS}

    def overlay(self, runs: Sequence[tuple[str, Series]], title: str) -> list[Figure]:
        from bridge.analysis import report as plots  # matplotlib: see figures()

        data = [(label, run_data_of(s)) for label, s in runs]
        return [Figure("profile.png", "Measured profiles along x", lambda p: plots.plot_profiles(p, data, title)),
                Figure("error.png", "Profile errors along x (legends: the summaries' window)",
                       lambda p: plots.plot_errors(p, data, title))]

    def report_sections(self, out_dir: Path, rig: Rig, out: RunOutput, summary: Mapping[str, Any]) -> list[str]:
        lines = ["## Bus load (modelled from the harness, worst-case stuffing)", "",
                 "| bus | frames/s | load % | frames sent in the run |", "|---|---:|---:|---:|"]
        frames = summary.get("frames", {})
        for b in bus_loads(rig.harness):
            lines.append(f"| {b.bus.name} | {b.frames_per_s:.0f} | {100 * b.load:.1f} | {frames.get(b.bus.name, '')} |")
        if "profile_sha256" not in summary:
            return lines
        rows = cross_correlation_table(rig, self._data(rig, out), out.logs)
        (out_dir / "correlation.csv").write_text(correlation_csv(rows))
        table = TABLE_4 if summary.get("compensation") == "none" else TABLE_5
        which = "Table 4 (uncompensated)" if table is TABLE_4 else "Table 5 (compensated)"
        lines += ["", "## Cross-correlation with the measured profile", "",
                  "Pearson r of each variable, put on the profile's x grid through the PMAC's x encoder, with "
                  "the measured surface height z(x) (negative in the groove), beside the thesis's "
                  f"{which}; see `bridge/analysis/correlation.py` (our z encoder counts the other way: "
                  "its sign is opposite). Also in `correlation.csv`.", "",
                  correlation_markdown(rows, table)]
        return lines

    def compare_sections(self, runs: Sequence[tuple[str, CompareSource]]) -> list[str]:
        tables: list[tuple[str, list[CorrelationRow]]] = []
        for label, src in runs:
            rows = _correlation_of(src)
            if rows:
                tables.append((label, rows))
        if not tables:
            return []
        lines = ["## Cross-correlation with the measured profile", "",
                 "| variable | " + " | ".join(label for label, _ in tables) + " |", "|---|" + "---:|" * len(tables)]
        for i, row in enumerate(tables[0][1]):
            cells = []
            for _, rows in tables:
                rr = rows[i] if i < len(rows) else None
                cells.append(f"{rr.r:.4f}" if rr is not None and np.isfinite(rr.r) else "n/a")
            lines.append(f"| {row.label} | " + " | ".join(cells) + " |")
        return lines


def run_data_of(s: Series) -> groove.RunData:
    """A :class:`~bridge.analysis.groove.RunData` (profile and error only) from a profile series."""
    x, desired, measured, error, encoder, deflection = (np.asarray(s[c], dtype=np.float64) for c in PROFILE_COLUMNS)
    return groove.RunData(x, desired, measured, error, encoder, deflection)


def _correlation_of(src: CompareSource) -> list[CorrelationRow]:
    if src.directory is not None and (src.directory / "correlation.csv").is_file():
        return read_correlation_csv(src.directory / "correlation.csv")
    rec = src.recording
    if rec is None or rec.run is None:
        return []
    try:
        return cross_correlation_table(rec.rig, groove.run_data(rec.rig, rec.run), rec.run.logs)
    except groove.NoGroove:
        return []


LINEAR_GROOVE = ThesisGroove("linear-groove", "linear-groove", "linear slotting cut, depth ramp (§5.2)")
SINE_GROOVE_1 = ThesisGroove("sine-groove-1", "sine-groove-1", "one-period modified sine groove (§5.3.1)")
SINE_GROOVE_2 = ThesisGroove("sine-groove-2", "sine-groove-2", "two-period modified sine groove (§5.3.2)")

#: The family's experiments, in the order ``hilbridge run --help`` lists them.
EXPERIMENTS: tuple[ThesisGroove, ...] = (LINEAR_GROOVE, SINE_GROOVE_1, SINE_GROOVE_2)
