"""§5.7 large grooves (Hood 2003): the experiment's settings, summary and figures (Fig. 55–59 style).

``hilbridge run large-groove --tool 3.0mm`` is the rough pass alone (error from the
1.5 mm radius, Fig. 55); ``--tool 0.8mm`` the finish sweep over the rough pass's section
(error from 1.6 mm, Fig. 57), with ``--compensation none|deflection``. The second tool
of §5.7.1 is ``--set machine.tool_instance=2``. ``python -m bridge.experiments.large_groove_figures``
regenerates every figure and number of docs/large-grooves.md (into out/, or docs/ with ``--write-docs``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bridge.analysis.hashing import sha256_of_arrays
from bridge.experiments.contract import (
    Experiment,
    Figure,
    Metric,
    Options,
    Presets,
    Reference,
    Series,
    Summary,
)
from bridge.rig.config import Rig, make_rig
from bridge.rig.specs import LARGE_GROOVE_RIG
from bridge.runtime.results import RunOutput
from firmware_sim.base import ArrayF, ParamError, Params, ParamValue
from firmware_sim.large_groove import TOOLS, tool_stiffness_n_per_m
from firmware_sim.large_groove_model import CrossSection, radius_error_um
from firmware_sim.motion import (
    LARGE_GROOVE_AXIS_Z_MM,
    LARGE_GROOVE_FINISH_RADIUS_MM,
    LARGE_GROOVE_ROUGH_RADIUS_MM,
)
from firmware_sim.pmac import program_duration_s

DEFAULT_TOOL = "0.8mm"
#: The load cell's charge-amplifier range for this rig: ±10 V = ±100 N (the 3.0 mm rough
#: pass pushes ~55 N; the thesis harness's 0.5 V/N would clip at 20 N).
FORCE_VOLTS_PER_N = 0.1
#: Error evaluated up to this far inside the groove's rim (deg of γ): the rim itself is
#: where the ball leaves the stock.
RIM_MARGIN_DEG = 2.0
COMPENSATIONS = ("none", "deflection")
#: The central part of the section, |γ| <= this: clear of the entry and exit where the
#: PMAC's eq. 7 filter (τ = 0.13 s ≈ 10° of sweep) lags the engagement step.
CENTRAL_GAMMA_DEG = 35.0


def nominal_radius_mm(tool: str) -> float:
    """The radius the pass should leave: 1.5 mm (3.0 mm rough ball) or 1.6 mm (finish)."""
    return LARGE_GROOVE_ROUGH_RADIUS_MM if tool == "3.0mm" else LARGE_GROOVE_FINISH_RADIUS_MM


def gamma_limit_deg(tool: str) -> float:
    """|γ| over which the error is evaluated: the rim angle acos(z_axis/R) less RIM_MARGIN_DEG."""
    return math.degrees(math.acos(LARGE_GROOVE_AXIS_Z_MM / nominal_radius_mm(tool))) - RIM_MARGIN_DEG


def large_groove_values(tool: str | None, values: Mapping[str, ParamValue]) -> dict[str, ParamValue]:
    """Rig values of one pass: program, tool, force range, the DAQ's resultant mode and its stiffness model.

    Keys the user set explicitly (``values``) are left alone.
    """
    t = tool if tool is not None else str(values.get("large_groove.tool", DEFAULT_TOOL))
    if t not in TOOLS:
        raise ParamError(f"--tool {t!r} is not a large-groove tool: use one of {', '.join(TOOLS)} "
                         "(3.0mm = rough pass, 0.8mm = finish sweep)")
    probe = make_rig(LARGE_GROOVE_RIG, values={k: v for k, v in values.items()
                                               if k.startswith(("large_groove.", "machine."))})
    _, _, ka_model, kr_model = tool_stiffness_n_per_m(probe.params, t)
    out: dict[str, ParamValue] = {
        "large_groove.tool": t,
        "pmac.program": "large-groove-rough" if t == "3.0mm" else "large-groove-finish",
        "harness.force_volts_per_n": FORCE_VOLTS_PER_N,
        "pmac.force_n_per_volt": 1.0 / FORCE_VOLTS_PER_N,
        # the rough pass is a slot along x (normal = z throughout, as the thesis's slots);
        # the finish sweep's normal turns with γ: the DAQ takes the (F_y, F_z) resultant
        "daq.normal_channel": "fz" if t == "3.0mm" else "yz",
        "daq.model.axial_stiffness_n_per_m": ka_model,
        "daq.model.radial_stiffness_n_per_m": kr_model,
    }
    return {k: v for k, v in out.items() if k not in values or k == "large_groove.tool"}


def check_compensation(compensation: str | None) -> None:
    """Refuse a ``--compensation`` the large groove cannot run, saying why."""
    if compensation is not None and compensation not in COMPENSATIONS:
        raise ParamError(f"large-groove supports --compensation {' or '.join(COMPENSATIONS)}, not {compensation!r}: "
                         "the PMAC has no desired depth along the sweep (depth) and pmac-only acts on z alone")


def section_error(machine_logs: Mapping[str, ArrayF], tool: str) -> tuple[ArrayF, ArrayF]:
    """(γ rad, nominal − measured radius µm) of the run's final cross-section."""
    g = machine_logs["section_gamma_rad"]
    sec = CrossSection(machine_logs["section_radius_um"], math.degrees(float(g[1] - g[0])))
    return radius_error_um(sec, nominal_radius_mm(tool) * 1000.0, gamma_limit_deg(tool))


def summarize(name: str, rig: Rig, out: RunOutput) -> dict[str, Any]:
    """Summary of one large-groove run (keys in docs/large-grooves.md)."""
    m = out.logs["machine"]
    tool = str(rig.params["large_groove.tool"])
    g, e = section_error(m, tool)
    i = int(np.argmax(np.abs(e)))
    s: dict[str, Any] = {
        "experiment": name, "tool": tool, "compensation": str(rig.params["pmac.compensation"]),
        "tool_instance": int(rig.params["machine.tool_instance"]), "seed": int(rig.params["run.seed"]),
        "transport": out.transport.value, "nominal_radius_mm": nominal_radius_mm(tool),
        "gamma_limit_deg": gamma_limit_deg(tool),
        "max_radius_error_um": float(np.max(np.abs(e))), "max_radius_error_gamma_deg": math.degrees(float(g[i])),
        "rms_radius_error_um": float(np.sqrt(np.mean(e * e))), "mean_radius_error_um": float(np.mean(e)),
        "central_gamma_deg": CENTRAL_GAMMA_DEG,
        "max_radius_error_central_um": float(np.max(np.abs(e[np.abs(g) <= math.radians(CENTRAL_GAMMA_DEG)]))),
        "max_normal_force_n": float(np.max(m["pass_force_n"], initial=0.0)),
        "max_deflection_um": float(np.max(m["pass_deflection_um"], initial=0.0)),
        "profile_sha256": sha256_of_arrays(g, e),
    }
    if tool == "0.8mm":
        _, e0 = stock_error(m)
        s["stock_max_radius_error_um"] = float(np.max(np.abs(e0)))
    s.update({"sim_time_s": out.sim_time_s, "wall_time_s": out.wall_time_s,
              "frames": {n: st.get("frames_by_bus", {}) for n, st in out.stats.items()}})
    return s


def stock_error(m: Mapping[str, ArrayF]) -> tuple[ArrayF, ArrayF]:
    """The finish pass's stock (the rough section) against the 1.6 mm radius."""
    g = m["section_gamma_rad"]
    sec = CrossSection(m["section_before_um"], math.degrees(float(g[1] - g[0])))
    return radius_error_um(sec, LARGE_GROOVE_FINISH_RADIUS_MM * 1000.0, gamma_limit_deg("0.8mm"))


# --- plots -------------------------------------------------------------------------------


def plot_section_errors(path: Path, runs: Sequence[tuple[str, ArrayF, ArrayF]], title: str,
                        nominal_mm: float) -> None:
    """Radius error vs position across the groove y = ρ·sin γ (Fig. 55/57 style); each legend
    gives max |e| and rms over the γ window the summary uses (:func:`section_error`)."""
    import matplotlib.pyplot as plt  # matplotlib costs ~1 s to import: only when a figure is drawn

    from bridge.analysis.report import STYLE, save_figure

    with plt.rc_context(STYLE):  # type: ignore[arg-type]
        fig, ax = plt.subplots(figsize=(7, 3.4))
        for label, g, e in runs:
            y_mm = (nominal_mm * 1000.0 - e) * np.sin(g) / 1000.0
            ax.plot(y_mm, e, lw=1.0, label=f"{label}: max |e| {np.max(np.abs(e)):.1f} µm, "
                                           f"rms {np.sqrt(np.mean(e * e)):.1f} µm")
        ax.axhline(0, color="k", lw=0.6)
        ax.set_xlabel("y across the groove [mm]")
        ax.set_ylabel(f"error from {nominal_mm:g} mm radius [µm]\n(> 0: material left)")
        ax.set_title(title)
        ax.legend(loc="best")
        save_figure(fig, path)


def plot_normal_force(path: Path, runs: Sequence[tuple[str, Mapping[str, ArrayF]]], title: str) -> None:
    """Per tooth pass: thrust along the local normal and the deflection it causes, vs γ."""
    import matplotlib.pyplot as plt  # only when a figure is drawn (see plot_section_errors)

    from bridge.analysis.report import STYLE, save_figure

    with plt.rc_context(STYLE):  # type: ignore[arg-type]
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 4.6), sharex=True)
        for label, m in runs:
            sel = m["pass_force_n"] > 0
            g = np.degrees(m["pass_gamma_rad"][sel])
            a1.plot(g, m["pass_force_n"][sel], ".", ms=1.5, label=label)
            a2.plot(g, m["pass_deflection_um"][sel], ".", ms=1.5, label=label)
        a1.set_ylabel("thrust F_t along n(γ) [N]")
        a2.set_ylabel("deflection along n(γ) [µm]")
        a2.set_xlabel("sweep angle γ [deg]")
        a1.set_title(title)
        a1.legend(loc="best", markerscale=6)
        save_figure(fig, path)


# --- the experiment ------------------------------------------------------------------------

METRICS = (
    Metric("nominal_radius_mm", "nominal radius of the pass", "mm", 2),
    Metric("max_radius_error_um", "max |radius error| (rim − 2° window)", "µm", 1),
    Metric("max_radius_error_central_um", f"max |radius error|, |γ| ≤ {CENTRAL_GAMMA_DEG:g}°", "µm", 1),
    Metric("rms_radius_error_um", "rms radius error", "µm", 1),
    Metric("mean_radius_error_um", "mean radius error (> 0: material left)", "µm", 1),
    Metric("max_radius_error_gamma_deg", "where the max error is (sweep angle γ)", "°", 1),
    Metric("stock_max_radius_error_um", "stock left by the rough pass: max |error| from 1.6 mm", "µm", 1),
    Metric("max_normal_force_n", "max thrust along the local normal", "N", 1),
    Metric("max_deflection_um", "max deflection along the local normal", "µm", 1),
)

_TABLE_7 = "Table 7 (compensated vs none); its numbers are lost from the text"


class LargeGroove(Experiment):
    """§5.7: the rough pass (``--tool 3.0mm``) or the finish sweep (``--tool 0.8mm``)."""

    name = "large-groove"
    description = "large groove (§5.7): --tool 3.0mm rough pass along x, --tool 0.8mm finish sweep of γ"
    spec = LARGE_GROOVE_RIG
    source = "Hood 2003"
    source_kind = "thesis"
    options: Mapping[str, str] = {"tool": "large_groove.tool", "compensation": "pmac.compensation"}
    metrics = METRICS
    default_metrics = ("max_radius_error_um", "max_radius_error_central_um", "rms_radius_error_um",
                       "max_normal_force_n", "max_deflection_um")
    needs_logs = ("machine",)
    series_file = "section.csv"
    series_columns = ("gamma_rad", "y_mm", "error_um", "nominal_radius_mm")

    def presets(self, options: Options, sets: Mapping[str, ParamValue]) -> Presets:
        check_compensation(options.compensation)
        explicit: dict[str, ParamValue] = {}
        if options.compensation is not None:
            explicit["pmac.compensation"] = options.compensation
        tool_values = large_groove_values(options.tool, sets)
        if options.tool is None:
            return Presets(tool_values, explicit)
        return Presets({}, {**tool_values, **explicit})

    def duration_s(self, params: Params) -> float:
        return program_duration_s(params)

    def summarize(self, rig: Rig, out: RunOutput) -> Summary:
        return summarize(self.name, rig, out)

    def references(self, summary: Mapping[str, Any]) -> tuple[Reference, ...]:
        rough = summary.get("tool") == "3.0mm"
        return (Reference("nominal_radius_mm", "1.5 mm" if rough else "1.6 mm",
                          "Fig. 55 (rough pass)" if rough else "Fig. 57 (finish pass)"),
                Reference("max_radius_error_um", "lost", _TABLE_7),
                Reference("max_radius_error_central_um", "lost", _TABLE_7))

    def figures(self, rig: Rig, out: RunOutput, summary: Mapping[str, Any]) -> list[Figure]:
        m = out.logs["machine"]
        tool = str(summary["tool"])
        runs = [(f"{summary['compensation']}, tool {summary['tool_instance']}", *section_error(m, tool))]
        if tool == "0.8mm":
            runs.append(("stock (rough pass)", *stock_error(m)))
        title = self.title(summary)
        nominal = nominal_radius_mm(tool)
        return [Figure("section_error.png", f"Radius error across the groove from {nominal:g} mm "
                       f"({'Fig. 55' if tool == '3.0mm' else 'Fig. 57'} style); the legend's numbers are the summary's",
                       lambda p: plot_section_errors(p, runs, title, nominal)),
                Figure("normal_force.png", "Thrust and deflection along the local normal per tooth pass",
                       lambda p: plot_normal_force(p, [(str(summary["compensation"]), m)], title))]

    def series(self, rig: Rig, out: RunOutput) -> Series | None:
        m = out.logs["machine"]
        tool = str(rig.params["large_groove.tool"])
        g, e = section_error(m, tool)
        nominal = nominal_radius_mm(tool)
        s: Series = {"gamma_rad": g, "y_mm": (nominal * 1000.0 - e) * np.sin(g) / 1000.0, "error_um": e,
                     "nominal_radius_mm": np.full(g.shape, nominal)}
        return s

    def overlay(self, runs: Sequence[tuple[str, Series]], title: str) -> list[Figure]:
        nominal = float(runs[0][1]["nominal_radius_mm"][0])
        mixed = any(float(s["nominal_radius_mm"][0]) != nominal for _, s in runs)
        data = [(label, s["gamma_rad"], s["error_um"]) for label, s in runs]
        caption = "Radius errors across the groove" + (" (passes of both tools: each from its own nominal radius)"
                                                      if mixed else f" from {nominal:g} mm")
        return [Figure("section_error.png", caption, lambda p: plot_section_errors(p, data, title, nominal))]


LARGE_GROOVE = LargeGroove()

#: The family's experiments.
EXPERIMENTS: tuple[LargeGroove, ...] = (LARGE_GROOVE,)
