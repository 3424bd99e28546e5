"""§5.7 large grooves: the experiment's settings, summary and plots (Fig. 55–59 style).

``hilbridge run large-groove --tool 3.0mm`` is the rough pass alone (error from the
1.5 mm radius, Fig. 55); ``--tool 0.8mm`` the finish sweep over the rough pass's section
(error from 1.6 mm, Fig. 57), with ``--compensation none|deflection``. The second tool
of §5.7.1 is ``--set machine.tool_instance=2``. ``python -m bridge.experiments.large_groove_figures --out DIR``
regenerates every figure and number of docs/large-grooves.md.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bridge.runtime.results import json_text
from firmware_sim.base import ArrayF, ParamError, ParamValue
from firmware_sim.large_groove import TOOLS, tool_stiffness_n_per_m
from firmware_sim.large_groove_model import radius_error_um
from firmware_sim.motion import (
    LARGE_GROOVE_AXIS_Z_MM,
    LARGE_GROOVE_FINISH_RADIUS_MM,
    LARGE_GROOVE_ROUGH_RADIUS_MM,
)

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
    if tool is not None and str(values.get("large_groove.tool", tool)) != tool:
        raise ParamError(f"--tool {tool} and large_groove.tool = {values['large_groove.tool']} disagree: give one")
    if t not in TOOLS:
        raise ParamError(f"--tool {t!r} is not a large-groove tool: use one of {', '.join(TOOLS)} "
                         "(3.0mm = rough pass, 0.8mm = finish sweep)")
    from bridge.rig.config import make_rig
    from bridge.rig.specs import LARGE_GROOVE_RIG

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
    if compensation is not None and compensation not in COMPENSATIONS:
        raise ParamError(f"large-groove supports --compensation {' or '.join(COMPENSATIONS)}, not {compensation!r}: "
                         "the PMAC has no desired depth along the sweep (depth) and pmac-only acts on z alone")


def section_error(machine_logs: Mapping[str, ArrayF], tool: str) -> tuple[ArrayF, ArrayF]:
    """(γ rad, nominal − measured radius µm) of the run's final cross-section."""
    from firmware_sim.large_groove_model import CrossSection

    g = machine_logs["section_gamma_rad"]
    sec = CrossSection(machine_logs["section_radius_um"], math.degrees(float(g[1] - g[0])))
    return radius_error_um(sec, nominal_radius_mm(tool) * 1000.0, gamma_limit_deg(tool))


def summarize(exp: Any, rig: Any, out: Any) -> dict[str, Any]:
    """Summary of one large-groove run (keys in docs/large-grooves.md)."""
    from bridge.analysis.hashing import sha256_of_arrays

    m = out.logs["machine"]
    tool = str(rig.params["large_groove.tool"])
    g, e = section_error(m, tool)
    i = int(np.argmax(np.abs(e)))
    s: dict[str, Any] = {
        "experiment": exp.name, "tool": tool, "compensation": str(rig.params["pmac.compensation"]),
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
    from firmware_sim.large_groove_model import CrossSection

    g = m["section_gamma_rad"]
    sec = CrossSection(m["section_before_um"], math.degrees(float(g[1] - g[0])))
    return radius_error_um(sec, LARGE_GROOVE_FINISH_RADIUS_MM * 1000.0, gamma_limit_deg("0.8mm"))


# --- plots -------------------------------------------------------------------------------


def plot_section_errors(path: Path, runs: Sequence[tuple[str, ArrayF, ArrayF]], title: str,
                        nominal_mm: float) -> None:
    """Radius error vs position across the groove y = ρ·sin γ (Fig. 55/57 style)."""
    import matplotlib.pyplot as plt

    from bridge.analysis.report import STYLE, save_figure

    with plt.rc_context(STYLE):  # type: ignore[arg-type]
        fig, ax = plt.subplots(figsize=(7, 3.4))
        for label, g, e in runs:
            y_mm = (nominal_mm * 1000.0 - e) * np.sin(g) / 1000.0
            ax.plot(y_mm, e, lw=1.0, label=f"{label}: max |e| {np.max(np.abs(e)):.1f} µm")
        ax.axhline(0, color="k", lw=0.6)
        ax.set_xlabel("y across the groove [mm]")
        ax.set_ylabel(f"error from {nominal_mm:g} mm radius [µm]\n(> 0: material left)")
        ax.set_title(title)
        ax.legend(loc="best")
        save_figure(fig, path)


def plot_normal_force(path: Path, runs: Sequence[tuple[str, Mapping[str, ArrayF]]], title: str) -> None:
    """Per tooth pass: thrust along the local normal and the deflection it causes, vs γ."""
    import matplotlib.pyplot as plt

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


def write_report(out_dir: Path, exp: Any, rig: Any, run: Any, summary: Mapping[str, Any]) -> Path:
    """Plots and report.md of one large-groove run."""
    out_dir.mkdir(parents=True, exist_ok=True)
    m = run.logs["machine"]
    tool = str(summary["tool"])
    g, e = section_error(m, tool)
    runs = [(f"{summary['compensation']}, tool {summary['tool_instance']}", g, e)]
    if tool == "0.8mm":
        runs.append(("stock (rough pass)", *stock_error(m)))
    title = f"large groove, {tool} ball — {summary['compensation']}"
    plot_section_errors(out_dir / "section_error.png", runs, title, nominal_radius_mm(tool))
    plot_normal_force(out_dir / "normal_force.png", [(str(summary["compensation"]), m)], title)
    (out_dir / "summary.json").write_text(json_text(summary) + "\n")
    md = [f"# {title}", "", "| quantity | value |", "|---|---|"]
    md += [f"| `{k}` | {v:.4g} |" if isinstance(v, float) else f"| `{k}` | {v} |"
           for k, v in summary.items() if not isinstance(v, dict | list)]
    md += ["", "![section error](section_error.png)", "", "![normal force](normal_force.png)"]
    (out_dir / "report.md").write_text("\n".join(md) + "\n")
    return out_dir / "report.md"


