"""Cross-correlation of the logged variables with the measured groove profile (Tables 4/5).

Hood (2003) §5.5 correlates every variable the rig acquired during a cut with the
Talysurf profile of the groove it left. Here, from a run's logs alone:

* the profile is the measured surface height along the groove,
  ``z_m(x) = −d_m(x)`` in µm (:attr:`bridge.analysis.groove.RunData.measured_depth_um`,
  negative in the groove, as the thesis's Fig. 39/42 plot it), on its x grid;
* a time series v(t) is put on that grid through the PMAC's x encoder: the loop log gives
  x_enc(t_k) at the loop ticks t_k of the groove step; t(x) is its inverse (linear
  interpolation of t_k against the running maximum of x_enc, so it is monotonic), and
  v(x) = v(t(x)) by linear interpolation in time. The workpiece surface before cutting is
  already a function of x and is interpolated directly;
* the coefficient is Pearson's

      r = Σ (z_i − z̄)(v_i − v̄) / sqrt(Σ (z_i − z̄)² · Σ (v_i − v̄)²)

  over the grid points whose time lies inside v's logged range (``n`` of them). It is
  invariant to the variable's scale and offset (units do not matter) but not to its sign:
  a force that grows where the groove is deeper (z more negative) gives r < 0.

Sign conventions differ from the thesis's rig in one place: our z encoder counts up with
the tool going up (z positive away from the work), so it follows the profile with
r ≈ +1 where the thesis lists −0.9989 (its z readout was the other way round).
"""

from __future__ import annotations

import csv
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from bridge.runtime.logstore import LogColumn, column, row_blocks
from firmware_sim.base import ArrayF
from protocols.errors import HilbridgeError


@dataclass(frozen=True)
class Variable:
    """One correlated variable: where it is logged and its time base.

    ``time`` is the log's time array (s), or None for a function of x (``x_key`` in mm).
    ``channel`` picks a column of a 2-D log (0 x, 1 y, 2 z).
    """

    key: str
    label: str
    node: str
    column: str
    unit: str
    time: str | None = None
    x_key: str | None = None
    channel: int | None = None


#: The variables of Tables 4/5, in the thesis's order.
VARIABLES: tuple[Variable, ...] = (
    Variable("unfiltered_force", "Unfiltered cutting force (DAQ)", "daq", "daq_force_n", "N", "daq_t_s", channel=2),
    Variable("filtered_force", "Filtered cutting force (DAQ, Butterworth)", "daq", "daq_butter_n", "N", "daq_t_s"),
    Variable("captured_max_force", "Captured maximum force (DAQ)", "daq", "daq_captured_n", "N", "daq_t_s"),
    Variable("pmac_filtered_deflection", "Filtered tool deflection (PMAC)", "pmac", "pmac_deflection_m", "m",
             "loop_t_s"),
    Variable("z_encoder", "Z-axis encoder position (PMAC)", "pmac", "z_encoder_m", "m", "loop_t_s"),
    Variable("p_error", "Proportional error (PMAC, z PID P term)", "pmac", "z_p_v", "V", "loop_t_s"),
    Variable("i_error", "Integral error (PMAC, z PID I term)", "pmac", "z_i_v", "V", "loop_t_s"),
    Variable("d_error", "Derivative error (PMAC, z PID D term)", "pmac", "z_d_v", "V", "loop_t_s"),
    Variable("servo_voltage", "Servo voltage (PMAC, z)", "pmac", "z_servo_v", "V", "loop_t_s"),
    Variable("surface_before", "Workpiece surface before cutting", "machine", "surface_before_um", "um",
             x_key="surface_x_mm"),
)


@dataclass(frozen=True)
class CorrelationRow:
    """One line of the table: r is NaN when it is undefined (``note`` says why)."""

    key: str
    label: str
    r: float
    n: int
    note: str = ""


def pearson(a: ArrayF, b: ArrayF) -> float:
    """Pearson's r of two equal-length series; NaN if either is constant."""
    da = a - a.mean()
    db = b - b.mean()
    den = float(np.sqrt(np.dot(da, da) * np.dot(db, db)))
    return float(np.dot(da, db) / den) if den > 0 else float("nan")


def time_of_x(pmac: Mapping[str, ArrayF], x_mm: ArrayF) -> ArrayF:
    """t(x) in s along the groove, from the PMAC's loop log (x encoder vs loop time)."""
    from bridge.analysis.groove import groove_blocks, groove_window, interp_sorted

    i0, i1 = groove_window(pmac)

    def samples() -> Iterator[tuple[ArrayF, ArrayF]]:
        top = -np.inf  # the running maximum of x so far (carried across blocks)
        for xe, t in groove_blocks(pmac, i0, i1, "x_encoder_m", "loop_t_s"):
            xm = np.maximum.accumulate(np.maximum(xe * 1e3, top))
            top = float(xm[-1]) if xm.size else top
            yield xm, t

    return interp_sorted(x_mm, samples())  # the running maximum is sorted already


def interp_column(x: ArrayF, t_s: LogColumn, values: LogColumn, channel: int | None = None) -> ArrayF:
    """``np.interp(x, t, v)`` for a logged time column t (sorted) and its values v, read in blocks.

    Bit for bit the same as on the whole arrays: np.interp's value at x depends only on the
    two samples that bracket it, so each x is interpolated inside the block (of blocks that
    share their boundary sample) that holds its bracket; before the first sample it is the
    first value, after the last the last.
    """
    out = np.empty(x.shape)
    bounds = list(row_blocks(t_s))
    for k, (a, b) in enumerate(bounds):
        b = min(b + 1, len(t_s))  # the next block's first sample closes this block's last bracket
        t = t_s.read(a, b)
        sel = np.ones(x.shape, dtype=bool) if k == 0 else x >= t[0]
        if k + 1 < len(bounds):
            sel &= x < t[-1]
        if not sel.any():
            continue
        v = values.read(a, b)
        v = v[:, channel] if channel is not None and v.ndim == 2 else v
        out[sel] = np.interp(x[sel], t, v)
    return out


def resample(var: Variable, logs: Mapping[str, Mapping[str, ArrayF]], x_mm: ArrayF,
             t_of_x: ArrayF) -> tuple[ArrayF, npt.NDArray[np.bool_]]:
    """(values on the x grid, mask of grid points inside the variable's logged range).

    Time series are read in blocks (:func:`interp_column`): a run of any length.
    """
    log = logs.get(var.node, {})
    if var.column not in log:
        raise KeyError(f"{var.node} log has no {var.column!r}")
    if var.x_key is not None:
        v = np.asarray(log[var.column], dtype=np.float64)
        if var.channel is not None and v.ndim == 2:
            v = v[:, var.channel]
        xs = np.asarray(log[var.x_key], dtype=np.float64)
        inside = (x_mm >= xs[0]) & (x_mm <= xs[-1])
        return np.interp(x_mm, xs, v), inside
    assert var.time is not None  # internal: every variable has a time base or an x base
    ts = column(log, var.time)
    n = len(ts)
    if n == 0:
        return np.zeros_like(x_mm), np.zeros(x_mm.shape, dtype=bool)
    t_first, t_last = float(ts.read(0, 1)[0]), float(ts.read(n - 1, n)[0])
    inside = (t_of_x >= t_first) & (t_of_x <= t_last)
    return interp_column(t_of_x, ts, column(log, var.column), var.channel), inside


def cross_correlation_table(rig: object, run_data: object, logs: Mapping[str, Mapping[str, ArrayF]],
                            variables: Sequence[Variable] = VARIABLES) -> list[CorrelationRow]:
    """Pearson r of every variable with the measured profile z_m(x) (module docstring).

    Parameters
    ----------
    rig : the run's rig (unused by the maths; kept so callers pass what defines the run)
    run_data : :class:`bridge.analysis.groove.RunData` of the run (x grid, measured depth)
    logs : the run's logs, node -> name -> array
    variables : which variables (default: Tables 4/5's)
    """
    x_mm = np.asarray(run_data.x_mm, dtype=np.float64)  # type: ignore[attr-defined]
    profile_um = -np.asarray(run_data.measured_depth_um, dtype=np.float64)  # type: ignore[attr-defined]
    t_x = time_of_x(logs["pmac"], x_mm)
    rows: list[CorrelationRow] = []
    for var in variables:
        try:
            v, inside = resample(var, logs, x_mm, t_x)
        except KeyError as exc:
            rows.append(CorrelationRow(var.key, var.label, float("nan"), 0, f"not logged ({exc.args[0]})"))
            continue
        n = int(inside.sum())
        if n < 3:
            rows.append(CorrelationRow(var.key, var.label, float("nan"), n, "fewer than 3 points in its range"))
            continue
        r = pearson(profile_um[inside], v[inside])
        note = "constant over the groove" if np.isnan(r) else ""
        rows.append(CorrelationRow(var.key, var.label, r, n, note))
    return rows


def correlation_markdown(rows: Sequence[CorrelationRow], thesis: Mapping[str, float] | None = None) -> str:
    """The table as Markdown (with the thesis's value beside each when given)."""
    head = "| variable | cross-correlation coefficient | points |" + (" thesis |" if thesis else "")
    sep = "|---|---:|---:|" + ("---:|" if thesis else "")
    lines = [head, sep]
    for row in rows:
        r = f"{row.r:.4f}" if np.isfinite(row.r) else f"n/a ({row.note})"
        extra = ""
        if thesis:
            ref = thesis.get(row.key)
            extra = f" {ref:.4f} |" if ref is not None else " |"
        lines.append(f"| {row.label} | {r} | {row.n} |{extra}")
    return "\n".join(lines) + "\n"


def correlation_csv(rows: Sequence[CorrelationRow]) -> str:
    lines = ["key,variable,r,points,note"]
    for row in rows:
        label = row.label.replace('"', "'")
        lines.append(f'{row.key},"{label}",{row.r!r},{row.n},"{row.note}"')
    return "\n".join(lines) + "\n"


class CorrelationFileError(HilbridgeError, ValueError):
    """A file is not a correlation.csv of :func:`correlation_csv` (names the file)."""


def read_correlation_csv(path: Path) -> list[CorrelationRow]:
    """Inverse of :func:`correlation_csv`."""
    try:
        with path.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
        return [CorrelationRow(r["key"], r["variable"], float(r["r"]), int(r["points"]), r["note"]) for r in rows]
    except OSError as exc:
        raise CorrelationFileError(f"{path}: cannot read: {exc.strerror}") from exc
    except (KeyError, ValueError) as exc:
        raise CorrelationFileError(f"{path}: not a correlation.csv of `hilbridge report` ({exc!r})") from exc
