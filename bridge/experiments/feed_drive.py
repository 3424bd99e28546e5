"""The CNC feed drive of Tera et al. (2014): the 2 mm step and the hemisphere contours.

``hilbridge run feed-drive-step|forming-hemisphere --tuning milling|forming`` on the
feed-drive rig (:data:`bridge.rig.specs.FEED_DRIVE_RIG`: the PMAC-like controller in cascade
mode and three feed axes). The summaries are :func:`bridge.analysis.feed_drive.feed_drive_summary`
and :func:`~bridge.analysis.feed_drive.hemisphere_summary`; the figures are the paper's:

* Fig. 7, the technological (static) torque and its 6.66 N·m limit (``load.png``);
* Fig. 8, the velocity loops' step responses (:func:`plot_velocity_steps`, used by
  tools/feed_drive_report.py, which runs the velocity-step program);
* Fig. 9, the positioning error of the 2 mm move (``positioning_error.png``);
* Fig. 10, the velocity outputs and their oscillation (``velocity.png``);
* the hemisphere's path speed and XY path (``hemisphere.png``).

Every legend number is computed by the same function as the summary's, over the same instants.
docs/validation-feed-drive.md compares them with the paper; ``python tools/feed_drive_report.py``
regenerates that page's figures and numbers.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from bridge.analysis.feed_drive import (
    OSCILLATION_HIGHPASS_HZ,
    aligned_indices,
    circle_means,
    circle_stats,
    feed_drive_summary,
    hemisphere_summary,
    highpass,
    max_following_error_um,
    oscillation_rms,
)
from bridge.experiments.contract import (
    Experiment,
    Figure,
    Metric,
    Options,
    Presets,
    Reference,
    Series,
    Summary,
    Tuning,
)
from bridge.rig.config import Rig
from bridge.rig.specs import FEED_DRIVE_RIG
from bridge.runtime.results import Logs, RunOutput
from firmware_sim.base import ArrayF, ParamError, Params, ParamValue
from firmware_sim.cascade import param_value, run_duration_s
from firmware_sim.feed_drive import MAX_STATIC_TORQUE_NM, NOMINAL_TORQUE_NM
from firmware_sim.trajectory import Phase

SOURCE = "Tera et al. 2014"

#: What makes each experiment of the feed-drive rig (its presets; the rig's defaults are the
#: paper's step run). forming-hemisphere: XY circles at equal Z steps against a forming tool's
#: loads — the sheet pushes the tool up with 1.5 kN (+z on the head) and drags it with 0.5 kN
#: against its XY velocity (modelling choice: ISF forces of a ~1 mm sheet, far below F_max = 6.28 kN).
PRESETS: Mapping[str, Mapping[str, ParamValue]] = {
    "feed-drive-step": {"pmac.program": "step", "feed_drive.load_profile": "paper"},
    "forming-hemisphere": {"pmac.program": "hemisphere", "feed_drive.load_profile": "none",
                           "feed_drive.z.force_n": 1500.0, "feed_drive.drag_force_n": 500.0,
                           "pmac.settle_s": 0.5},
}

STYLE: dict[str, Any] = {"figure.dpi": 110, "axes.grid": True, "grid.alpha": 0.3, "font.size": 9, "legend.fontsize": 8}


# --- series: the aligned instants both logs share --------------------------------------------

def step_series(params: Mapping[str, ParamValue], controller: Logs, drive: Logs) -> Series:
    """The move axis at the instants the controller's and the drive's logs share: time, reference,
    true position, error x_ref − x (µm), true and reference velocity, phase, static torque."""
    a = str(param_value(params, "pmac.move_axis"))
    ic, idr = aligned_indices(controller, drive)
    ref, x = controller[f"{a}_ref_mm"][ic], drive[f"{a}_pos_mm"][idr]
    return {"t_s": drive["t_s"][idr], "ref_mm": ref, "pos_mm": x, "error_um": (ref - x) * 1e3,
            "vel_mm_per_min": drive[f"{a}_vel_mm_per_min"][idr],
            "ref_vel_mm_per_min": controller[f"{a}_ref_vel_mm_per_min"][ic],
            "phase": controller["phase"][ic].astype(np.float64),
            "static_torque_nm": drive[f"{a}_static_torque_nm"][idr]}


def hemisphere_series(controller: Logs, drive: Logs) -> Series:
    """The XY contours at the shared instants: time, true and reference x/y, path speed and its
    reference (mm/min), radial error (µm), move number and phase."""
    ic, idr = aligned_indices(controller, drive)
    x, y = drive["x_pos_mm"][idr], drive["y_pos_mm"][idr]
    rx, ry = controller["x_ref_mm"][ic], controller["y_ref_mm"][ic]
    return {"t_s": drive["t_s"][idr], "x_mm": x, "y_mm": y, "x_ref_mm": rx, "y_ref_mm": ry,
            "speed_mm_per_min": np.hypot(drive["x_vel_mm_per_min"][idr], drive["y_vel_mm_per_min"][idr]),
            "ref_speed_mm_per_min": np.hypot(controller["x_ref_vel_mm_per_min"][ic],
                                             controller["y_ref_vel_mm_per_min"][ic]),
            "radial_error_um": (np.hypot(x, y) - np.hypot(rx, ry)) * 1e3,
            "move": controller["move"][ic].astype(np.float64), "phase": controller["phase"][ic].astype(np.float64)}


def _cruise(s: Series) -> npt.NDArray[np.bool_]:
    return np.asarray(s["phase"] == Phase.CRUISE, dtype=bool)


# --- figures (matplotlib is imported when one is drawn: ~1 s a node process never needs) -------

def plot_positioning_error(path: Path, runs: Sequence[tuple[str, Series]], title: str) -> None:
    """Fig. 9: x_ref − x over the run, one panel per run (up to three; the tunings differ 10×),
    legends with the summary's ``max_following_error_um``."""
    import matplotlib.pyplot as plt

    panels = len(runs) if len(runs) <= 3 else 1
    with plt.rc_context(STYLE):  # type: ignore[arg-type]
        fig, axs = plt.subplots(1, panels, figsize=(3.2 + 3.8 * panels, 3.6), squeeze=False)
        for i, (label, s) in enumerate(runs):
            ax = axs[0][i if panels > 1 else 0]
            e_max = max_following_error_um(s["error_um"], s["phase"])
            ax.plot(s["t_s"], s["error_um"], lw=1.0, color=f"C{i}", label=f"{label}: max |e| {e_max:.1f} µm")
            ax.set(xlabel="t [s]", ylabel="x_ref − x [µm]")
            ax.legend(fontsize=8)
        fig.suptitle(f"{title}: positioning error (Fig. 9 style)", fontsize=9)
        fig.tight_layout()
        fig.savefig(path)
        plt.close(fig)


def plot_velocity(path: Path, runs: Sequence[tuple[str, Series]], title: str,
                  detail_s: tuple[float, float] | None = None) -> None:
    """Fig. 10: the slide velocity over the run, and its part above :data:`OSCILLATION_HIGHPASS_HZ`
    over a 20 ms detail of the cruise (default: the middle of the first run's cruise); legends
    with the summary's ``velocity_oscillation_mm_per_min`` (RMS over the whole cruise)."""
    import matplotlib.pyplot as plt

    if detail_s is None:
        t_c = runs[0][1]["t_s"][_cruise(runs[0][1])]
        mid = float(np.median(t_c)) if t_c.size else float(runs[0][1]["t_s"][-1]) / 2
        detail_s = (mid - 0.01, mid + 0.01)
    with plt.rc_context(STYLE):  # type: ignore[arg-type]
        fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 3.8))
        for i, (label, s) in enumerate(runs):
            t, v = s["t_s"], s["vel_mm_per_min"]
            a0.plot(t, v, lw=0.6, color=f"C{i}", label=label)
            rms = oscillation_rms(v, t, _cruise(s))
            hp = highpass(v, float(np.median(np.diff(t))), OSCILLATION_HIGHPASS_HZ)
            sel = (t >= detail_s[0]) & (t <= detail_s[1])
            a1.plot(t[sel] * 1e3, hp[sel], lw=0.7, color=f"C{i}", label=f"{label}: rms {rms:.2f} mm/min (cruise)")
        a0.set(xlabel="t [s]", ylabel="slide velocity [mm/min]", title="velocity outputs")
        a1.set(xlabel="t [ms]", ylabel=f"velocity above {OSCILLATION_HIGHPASS_HZ:g} Hz [mm/min]",
               title="detail: the oscillation (Fig. 10 style)")
        for a in (a0, a1):
            a.legend(fontsize=8)
        fig.suptitle(title, fontsize=9)
        fig.tight_layout()
        fig.savefig(path)
        plt.close(fig)


def plot_static_torque(path: Path, runs: Sequence[tuple[str, Series]], title: str,
                       failsafe: Sequence[tuple[str, Series]] = (), t_max_s: float | None = None) -> None:
    """Fig. 7: the technological (static) torque on the move axis against M_st,max = 6.66 N·m
    (legends with the summary's ``max_static_torque_nm``); with ``failsafe`` runs, a second panel
    of their references: the halt when the load exceeds the limit. ``t_max_s``: end of the time axis."""
    import matplotlib.pyplot as plt

    with plt.rc_context(STYLE):  # type: ignore[arg-type]
        fig, axs = plt.subplots(1, 2 if failsafe else 1, figsize=(11 if failsafe else 7, 3.8), squeeze=False)
        ax = axs[0][0]
        for i, (label, s) in enumerate(runs):
            ax.plot(s["t_s"], s["static_torque_nm"], color=f"C{i}" if len(runs) > 1 else "k",
                    label=f"{label}: max {float(np.max(s['static_torque_nm'])):.2f} N·m")
        ax.axhline(MAX_STATIC_TORQUE_NM, color="tab:red", ls="--", lw=1, label=f"M_st,max = {MAX_STATIC_TORQUE_NM} N·m")
        ax.axhline(NOMINAL_TORQUE_NM, color="gray", ls=":", lw=1, label=f"M_n = {NOMINAL_TORQUE_NM} N·m")
        ax.set(ylim=(0, 8), xlabel="t [s]", ylabel="static torque [N·m]", title=f"{title}: technological torque (Fig. 7)")
        ax.legend(loc="lower right", fontsize=8)
        if failsafe:
            for (label, s), style in zip(failsafe, ("-", "--", ":", "-."), strict=False):
                axs[0][1].plot(s["t_s"], s["ref_mm"], style, label=label)
            axs[0][1].set(xlabel="t [s]", ylabel="reference [mm]",
                          title=f"failsafe: halt when M_st > {MAX_STATIC_TORQUE_NM} N·m")
            axs[0][1].legend(fontsize=8)
        if t_max_s is not None:
            for a in axs[0]:
                a.set_xlim(0.0, t_max_s)
        fig.tight_layout()
        fig.savefig(path)
        plt.close(fig)


def plot_velocity_steps(path: Path, runs: Sequence[tuple[str, ArrayF, ArrayF]], step_mm_per_min: float,
                        step_t_s: float) -> None:
    """Fig. 8: the velocity loops' step responses, (label, t s, slide velocity mm/min) per run:
    raw (thin) and without the encoder chatter above :data:`OSCILLATION_HIGHPASS_HZ` (thick)."""
    import matplotlib.pyplot as plt

    with plt.rc_context(STYLE):  # type: ignore[arg-type]
        fig, ax = plt.subplots(figsize=(7, 4))
        for i, (label, t, v) in enumerate(runs):
            smooth = v - highpass(v, float(np.median(np.diff(t))), OSCILLATION_HIGHPASS_HZ)
            ax.plot((t - step_t_s) * 1e3, smooth, color=f"C{i}", label=label)
            ax.plot((t - step_t_s) * 1e3, v, color=f"C{i}", lw=0.4, alpha=0.4)
        ax.axhline(step_mm_per_min, color="gray", ls=":", lw=1)
        ax.set(xlim=(-5, 200), xlabel="t after the step [ms]", ylabel="slide velocity [mm/min]",
               title=f"Fig. 8: velocity step responses ({step_mm_per_min:g} mm/min step, velocity loop alone)")
        ax.legend(fontsize=8, loc="lower right")
        fig.tight_layout()
        fig.savefig(path)
        plt.close(fig)


def plot_hemisphere(path: Path, runs: Sequence[tuple[str, Series]], title: str) -> None:
    """The hemisphere contours: path speed over the run (legends with the summary's
    ``mean_speed_oscillation_mm_per_min``) and the XY path against the reference."""
    import matplotlib.pyplot as plt

    with plt.rc_context(STYLE):  # type: ignore[arg-type]
        fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 3.8))
        for i, (label, s) in enumerate(runs):
            means = circle_means(circle_stats(s["t_s"], s["move"], s["phase"], s["speed_mm_per_min"],
                                              s["ref_speed_mm_per_min"], s["radial_error_um"]))
            osc = means["mean_speed_oscillation_mm_per_min"]
            a0.plot(s["t_s"], s["speed_mm_per_min"], lw=0.5, color=f"C{i}",
                    label=f"{label}: oscillation {osc:.2f} mm/min")
            a1.plot(s["x_mm"], s["y_mm"], lw=0.8, color=f"C{i}",
                    label=f"{label}: radial error rms {means['mean_radial_error_rms_um']:.1f} µm")
        ref = runs[0][1]
        a1.plot(ref["x_ref_mm"], ref["y_ref_mm"], "k:", lw=0.8, label="reference")
        a0.set(xlabel="t [s]", ylabel="path speed |v_xy| [mm/min]", title="contours: feed")
        a1.set(xlabel="x [mm]", ylabel="y [mm]", aspect="equal", title="XY path")
        for a in (a0, a1):
            a.legend(fontsize=7)
        fig.suptitle(title, fontsize=9)
        fig.tight_layout()
        fig.savefig(path)
        plt.close(fig)


# --- the experiments --------------------------------------------------------------------------

class FeedDriveExperiment(Experiment):
    """An experiment of the feed-drive rig (the step and the hemisphere share everything else)."""

    spec = FEED_DRIVE_RIG
    source = SOURCE
    source_kind = "paper"
    options: Mapping[str, str] = {"tuning": "pmac.tuning"}
    needs_logs = ("pmac", "feed_drive")

    def __init__(self, name: str, description: str) -> None:
        self.name = name
        self.description = description

    def presets(self, options: Options, sets: Mapping[str, ParamValue]) -> Presets:
        explicit: dict[str, ParamValue] = {}
        if options.tuning is not None:
            try:
                explicit["pmac.tuning"] = Tuning(options.tuning).value
            except ValueError:
                raise ParamError(f"--tuning {options.tuning!r} is not one of {', '.join(t.value for t in Tuning)} "
                                 "(other gains: --set pmac.tuning=custom --set pmac.k_pp=…)") from None
        return Presets(dict(PRESETS[self.name]), explicit)

    def duration_s(self, params: Params) -> float:
        return run_duration_s(params)

    def _header(self, rig: Rig, out: RunOutput) -> Summary:
        return {"experiment": self.name, "tuning": str(rig.params["pmac.tuning"]),
                "transport": out.transport.value, "seed": int(rig.params["run.seed"])}

    def _footer(self, out: RunOutput) -> Summary:
        return {"sim_time_s": out.sim_time_s, "wall_time_s": out.wall_time_s,
                "frames": {n: s.get("frames_by_bus", {}) for n, s in out.stats.items()}}


class FeedDriveStep(FeedDriveExperiment):
    """``feed-drive-step``: 2 mm on ``pmac.move_axis`` at 240 mm/min against the paper's load (§3)."""

    metrics = (
        Metric("max_following_error_um", "max positioning error x_ref − x (from the move's start)", "µm", 1),
        Metric("error_at_move_end_um", "positioning error when the reference reaches the target", "µm", 1),
        Metric("velocity_oscillation_mm_per_min", f"velocity oscillation (rms above {OSCILLATION_HIGHPASS_HZ:g} Hz, "
               "cruise)", "mm/min", 2),
        Metric("velocity_ripple_mm_per_min", "velocity ripple (rms v − v_ref, cruise)", "mm/min", 1),
        Metric("overshoot_um", "overshoot beyond the target", "µm", 2),
        Metric("steady_state_error_um", "steady-state error (last 0.1 s)", "µm", 2),
        Metric("max_static_torque_nm", "max static torque", "N·m", 2),
        Metric("stopped_by_failsafe", "stopped by the failsafe", "", 0),
        Metric("end_t_s", "end of the run", "s", 3),
    )
    default_metrics = ("max_following_error_um", "error_at_move_end_um", "velocity_oscillation_mm_per_min",
                       "velocity_ripple_mm_per_min", "overshoot_um", "steady_state_error_um")
    series_columns = ("t_s", "error_um", "vel_mm_per_min", "phase", "static_torque_nm", "ref_mm")

    def summarize(self, rig: Rig, out: RunOutput) -> Summary:
        return {**self._header(rig, out), **feed_drive_summary(out.logs["pmac"], out.logs["feed_drive"], rig.params),
                **self._footer(out)}

    def references(self, summary: Mapping[str, Any]) -> tuple[Reference, ...]:
        tuning = summary.get("tuning")
        refs = [Reference("max_following_error_um", "4× smaller with the milling tuning than with forming",
                          "§4, Fig. 9 (digits lost; docs/validation-feed-drive.md)"),
                Reference("velocity_oscillation_mm_per_min", "significantly greater with the milling tuning",
                          "§4, Fig. 10"),
                Reference("overshoot_um", "none", "§4, Fig. 8 (said of the velocity step responses)"),
                Reference("steady_state_error_um", "none", "§4, Fig. 8 (said of the velocity step responses)"),
                Reference("max_static_torque_nm", f"{NOMINAL_TORQUE_NM} N·m, {MAX_STATIC_TORQUE_NM} N·m after 0.2 s",
                          "§3, Fig. 7"),
                Reference("stopped_by_failsafe", f"only above M_st,max = {MAX_STATIC_TORQUE_NM} N·m", "§3, eq. 7–9")]
        if tuning not in ("milling", "forming"):
            refs = [r for r in refs if r.key not in ("max_following_error_um", "velocity_oscillation_mm_per_min")]
        return tuple(refs)

    def figures(self, rig: Rig, out: RunOutput, summary: Mapping[str, Any]) -> list[Figure]:
        s = step_series(rig.params, out.logs["pmac"], out.logs["feed_drive"])
        runs = [(f"tuning: {summary.get('tuning')}", s)]
        title = self.title(summary)
        return [Figure("positioning_error.png", "Positioning error of the move (Fig. 9 style); the legend's number "
                       "is the summary's", lambda p: plot_positioning_error(p, runs, title)),
                Figure("velocity.png", "Velocity output and its oscillation (Fig. 10 style)",
                       lambda p: plot_velocity(p, runs, title)),
                Figure("load.png", "Static torque against the failsafe limit (Fig. 7 style)",
                       lambda p: plot_static_torque(p, runs, title))]

    def series(self, rig: Rig, out: RunOutput) -> Series | None:
        return step_series(rig.params, out.logs["pmac"], out.logs["feed_drive"])

    def overlay(self, runs: Sequence[tuple[str, Series]], title: str) -> list[Figure]:
        return [Figure("positioning_error.png", "Positioning errors (Fig. 9 style)",
                       lambda p: plot_positioning_error(p, runs, title)),
                Figure("velocity.png", "Velocity outputs and their oscillation (Fig. 10 style)",
                       lambda p: plot_velocity(p, runs, title))]


class FormingHemisphere(FeedDriveExperiment):
    """``forming-hemisphere``: circular XY contours at equal Z steps, as incremental forming runs them (§4)."""

    metrics = (
        Metric("mean_speed_oscillation_mm_per_min", f"path-speed oscillation (rms above {OSCILLATION_HIGHPASS_HZ:g} Hz,"
               " mean over the circles)", "mm/min", 2),
        Metric("mean_speed_ripple_mm_per_min", "path-speed ripple (rms |v| − |v_ref|, mean over the circles)",
               "mm/min", 1),
        Metric("mean_radial_error_rms_um", "radial contour error, rms (mean over the circles)", "µm", 2),
        Metric("mean_radial_error_max_um", "radial contour error, max (mean over the circles)", "µm", 2),
        Metric("stopped_by_failsafe", "stopped by the failsafe", "", 0),
    )
    default_metrics = ("mean_speed_oscillation_mm_per_min", "mean_speed_ripple_mm_per_min",
                       "mean_radial_error_rms_um", "mean_radial_error_max_um")
    series_columns = ("t_s", "x_mm", "y_mm", "x_ref_mm", "y_ref_mm", "speed_mm_per_min", "ref_speed_mm_per_min",
                      "radial_error_um", "move", "phase")

    def summarize(self, rig: Rig, out: RunOutput) -> Summary:
        return {**self._header(rig, out), **hemisphere_summary(out.logs["pmac"], out.logs["feed_drive"], rig.params),
                **self._footer(out)}

    def references(self, summary: Mapping[str, Any]) -> tuple[Reference, ...]:
        return (Reference("mean_speed_oscillation_mm_per_min",
                          "smaller with the forming tuning: the parts formed with it are smoother",
                          "§4 (Table 2's digits lost)"),)

    def figures(self, rig: Rig, out: RunOutput, summary: Mapping[str, Any]) -> list[Figure]:
        runs = [(f"tuning: {summary.get('tuning')}", hemisphere_series(out.logs["pmac"], out.logs["feed_drive"]))]
        title = self.title(summary)
        return [Figure("hemisphere.png", "Path speed on the contours and the XY path; the legends' numbers are the "
                       "summary's", lambda p: plot_hemisphere(p, runs, title))]

    def series(self, rig: Rig, out: RunOutput) -> Series | None:
        return hemisphere_series(out.logs["pmac"], out.logs["feed_drive"])

    def overlay(self, runs: Sequence[tuple[str, Series]], title: str) -> list[Figure]:
        return [Figure("hemisphere.png", "Path speeds and XY paths", lambda p: plot_hemisphere(p, runs, title))]


FEED_DRIVE_STEP = FeedDriveStep("feed-drive-step", "2 mm step of a Haas feed axis at 240 mm/min against the paper's load (§3)")
FORMING_HEMISPHERE = FormingHemisphere("forming-hemisphere",
                                       "circular XY contours at equal Z steps (incremental forming)")

#: The family's experiments.
EXPERIMENTS: tuple[FeedDriveExperiment, ...] = (FEED_DRIVE_STEP, FORMING_HEMISPHERE)
