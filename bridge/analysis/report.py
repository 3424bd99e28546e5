"""The groove figures, in the thesis's style (the report itself: bridge/experiments/reports.py).

Plots (each with units and a legend):

* ``profile.png`` — desired and measured groove profile along x (Fig. 24/26 style),
  with the uncompensated reference when one is given (``hilbridge compare``);
* ``error.png`` — profile error along x (Fig. 25/28 style);
* ``forces.png`` — the DAQ's chain: unfiltered F_z, Butterworth, captured maximum,
  first-order filtered (Fig. 15/41 style), plus what the PMAC read at 752 Hz;
* ``busload.png`` — load of every bus over time (10 ms windows) against its ceiling.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from bridge.analysis.groove import END_MARGIN_MM, RunData, Series, error_stats_um

STYLE: dict[str, Any] = {"figure.dpi": 110, "axes.grid": True, "grid.alpha": 0.3, "font.size": 9, "legend.fontsize": 8}


def save_figure(fig: Any, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_profiles(path: Path, runs: Sequence[tuple[str, RunData]], title: str) -> None:
    with plt.rc_context(STYLE):  # type: ignore[arg-type]
        fig, ax = plt.subplots(figsize=(7, 3.6))
        first = runs[0][1]
        ax.plot(first.x_mm, -first.desired_depth_um, "k--", lw=1.2, label="desired")
        for label, d in runs:
            ax.plot(d.x_mm, -d.measured_depth_um, lw=1.0, label=f"measured: {label}")
        ax.set_xlabel("x along the groove [mm]")
        ax.set_ylabel("surface height [µm]")
        ax.set_title(title)
        ax.legend(loc="lower left")
        save_figure(fig, path)


def plot_errors(path: Path, runs: Sequence[tuple[str, RunData]], title: str) -> None:
    """Profile error along x; each legend gives max |e| and rms over the window the summary uses
    (:func:`bridge.analysis.groove.error_stats_um`: the ends it leaves out are shaded)."""
    with plt.rc_context(STYLE):  # type: ignore[arg-type]
        fig, ax = plt.subplots(figsize=(7, 3.2))
        for label, d in runs:
            max_e, rms_e = error_stats_um(d.x_mm, d.error_um)
            ax.plot(d.x_mm, d.error_um, lw=1.0, label=f"{label}: max |e| {max_e:.2f} µm, rms {rms_e:.2f} µm")
        first = runs[0][1].x_mm
        for lo, hi in ((first[0], first[0] + END_MARGIN_MM), (first[-1] - END_MARGIN_MM, first[-1])):
            ax.axvspan(lo, hi, color="0.85", lw=0)
        ax.axhline(0, color="k", lw=0.6)
        ax.set_xlabel(f"x along the groove [mm] (shaded: the {END_MARGIN_MM:g} mm ends left out of max |e| and rms)")
        ax.set_ylabel("profile error (desired − measured depth) [µm]")
        ax.set_title(title)
        ax.legend(loc="best")
        save_figure(fig, path)


#: Points of a whole-run force line before it is drawn as its maximum per time bin.
PLOT_POINTS = 20_000


def envelope(series: Series, window_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Maximum of a series in consecutive windows of ``window_s`` from its first sample (the
    peak envelope of a whole run), read in blocks: one value per window in memory."""
    t0: float | None = None
    out = np.zeros(0)
    for t, f in series.blocks():
        if not len(t):
            continue
        if t0 is None:
            t0 = float(t[0])
        k = np.floor((t - t0) / window_s).astype(int)
        if k[-1] >= out.size:
            out = np.concatenate((out, np.full(int(k[-1]) + 1 - out.size, -np.inf)))
        np.maximum.at(out, k, f)
    if t0 is None:
        return np.zeros(0), np.zeros(0)
    keep = np.isfinite(out)
    return (t0 + (np.arange(out.size) + 0.5) * window_s)[keep], out[keep]


def whole_run_line(series: Series) -> tuple[np.ndarray, np.ndarray]:
    """A series to draw over the whole run: as logged up to :data:`PLOT_POINTS` samples, else
    its maximum per bin of 1/PLOT_POINTS of the run (a smooth force looks the same)."""
    n = len(series.t_s)
    if n <= PLOT_POINTS:
        return series.read()
    t_first, t_last = float(series.t_s.read(0, 1)[0]), float(series.t_s.read(n - 1, n)[0])
    return envelope(series, max((t_last - t_first) / PLOT_POINTS, 1e-9))


def plot_forces(path: Path, d: RunData, title: str, window_s: tuple[float, float] | None = None) -> None:
    """Whole run (``window_s`` None): peak envelope and filtered forces; else the chain in detail."""
    with plt.rc_context(STYLE):  # type: ignore[arg-type]
        fig, ax = plt.subplots(figsize=(7, 3.6))
        if window_s is None:
            if "raw" in d.forces:
                ax.plot(*envelope(d.forces["raw"], 0.006), lw=0.8, color="0.6", label="peak per revolution (DAQ A/D)")
            if "captured" in d.forces:
                ax.plot(*envelope(d.forces["captured"], 0.006), lw=1.0, label="captured maximum (per revolution)")
            for key, label in (("filtered", "DAQ first-order filtered"), ("pmac_filtered", "PMAC filtered (eq. 7)")):
                if key in d.forces:
                    ax.plot(*whole_run_line(d.forces[key]), lw=1.4, label=label)
            ax.set_title(title + ": forces over the run (Fig. 27/38 style)")
        else:
            for key, label, style in (
                ("raw", "unfiltered F_z (DAQ A/D)", dict(lw=0.6, alpha=0.7)),
                ("butter", "Butterworth", dict(lw=0.9)),
                ("captured", "captured maximum", dict(lw=1.3)),
                ("filtered", "first-order filtered", dict(lw=1.4)),
            ):
                series = d.forces.get(key)
                if series is not None:
                    ax.plot(*series.window(*window_s), label=label, **style)  # type: ignore[arg-type]
            if "pmac_read" in d.forces:
                ax.plot(*d.forces["pmac_read"].window(*window_s), "o", ms=4, label="PMAC A/D read at 752 Hz")
            ax.set_title(title + f": the DAQ chain over {1000 * (window_s[1] - window_s[0]):.0f} ms (Fig. 15/41 style)")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("F_z [N]")
        ax.legend(loc="upper left", fontsize=7)
        save_figure(fig, path)


def plot_busload(path: Path, d: RunData, ceilings: Mapping[str, float]) -> None:
    with plt.rc_context(STYLE):  # type: ignore[arg-type]
        fig, ax = plt.subplots(figsize=(7, 3.0))
        for bus, (t, load) in d.bus_load.items():
            line = ax.plot(t, 100 * load, lw=1.0, label=f"{bus} (mean {100 * np.mean(load):.1f} %)")
            if bus in ceilings:
                ax.axhline(100 * ceilings[bus], ls=":", color=line[0].get_color(), lw=0.8)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("bus load [%] (worst-case stuffing)")
        ax.set_ylim(0, 100)
        ax.set_title(f"bus load per {1e3 * d.bus_load_window_s:g} ms window (dotted: ceiling)")
        ax.legend(loc="upper right")
        save_figure(fig, path)
