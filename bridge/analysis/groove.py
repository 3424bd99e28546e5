"""What a groove run measured: profile, errors, deflections, forces, bus load.

Everything here is computed from the devices' logs after the run, as an experimenter
would from the rig's data files; nothing here feeds back into a run.

Definitions (µm, along the groove's x):

* desired depth d_d(x): the motion program's depth profile (PMAC log);
* measured depth d_m(x): the profilometer's reading of the cut surface, tilt removed;
* profile error e(x) = d_d(x) − d_m(x);
* measured deflection δ_m(x) = d_enc(x) − d_m(x): how much shallower the groove is than
  where the z slide went (its encoder), i.e. the tool deflection left in the part;
* predicted deflection: the DAQ's stiffness model (or, in pmac-only mode, the PMAC's
  F̄_z/k_n with F̄_z its eq.-7 filtered force);
* multiplication factor = max δ_m / max predicted deflection (pmac-only, §5.2.1).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from bridge.analysis.hashing import logs_hash, sha256_of_arrays
from bridge.rig.config import Rig
from bridge.runtime.logstore import LogColumn, column, row_blocks, rows_between, searchsorted
from bridge.runtime.results import RunOutput
from bridge.runtime.traffic import TRAFFIC_COLUMNS, TRAFFIC_WINDOW_NS
from firmware_sim.base import ArrayF
from protocols.busload import bus_loads, frame_time_s
from protocols.errors import HilbridgeError


@dataclass(frozen=True)
class Series:
    """A logged signal against its time, read from the logs as needed (the report's plots).

    ``channel`` picks one column of a multi-channel log (the DAQ's F_z of ``daq_force_n``).
    """

    t_s: LogColumn
    values: LogColumn
    channel: int | None = None

    def read(self, start: int = 0, stop: int | None = None) -> tuple[ArrayF, ArrayF]:
        """(t, value) of rows ``start`` to ``stop``."""
        v = self.values.read(start, stop)
        return self.t_s.read(start, stop), (v[:, self.channel] if self.channel is not None and v.ndim == 2 else v)

    def blocks(self) -> Iterator[tuple[ArrayF, ArrayF]]:
        """(t, value) in consecutive blocks of bounded size."""
        for start, t in self.t_s.blocks():
            yield t, self.read(start, start + len(t))[1]

    def window(self, t_from: float, t_to: float) -> tuple[ArrayF, ArrayF]:
        """(t, value) with ``t_from <= t < t_to``."""
        return self.read(searchsorted(self.t_s, t_from, "left"), searchsorted(self.t_s, t_to, "left"))


@dataclass
class RunData:
    """The profile the report plots and the summary reduces, and the series the report plots."""

    x_mm: ArrayF
    desired_depth_um: ArrayF
    measured_depth_um: ArrayF
    error_um: ArrayF
    encoder_depth_um: ArrayF
    measured_deflection_um: ArrayF
    forces: dict[str, Series] = field(default_factory=dict)
    bus_load: dict[str, tuple[ArrayF, ArrayF]] = field(default_factory=dict)
    #: the window of the bus-load series, s (10 ms, longer for a long run: :func:`bus_load_series`)
    bus_load_window_s: float = TRAFFIC_WINDOW_NS / 1e9
    #: maximum of the predicted deflection inside the groove (DAQ model, or the PMAC's in pmac-only)
    max_predicted_deflection_um: float = float("nan")


class Named(Protocol):
    """Anything with the experiment's name (an :class:`bridge.experiments.contract.Experiment`)."""

    @property
    def name(self) -> str: ...


class NoGroove(HilbridgeError, ValueError):
    """The run never cut a groove (a program without one, or it stopped before its groove step)."""


def groove_window(pmac: Mapping[str, ArrayF]) -> tuple[int, int]:
    """Index range of the PMAC loop log that was inside the groove step (read in blocks)."""
    first = last = -1
    for start, block in column(pmac, "in_groove").blocks():
        inside = np.flatnonzero(block > 0.5)
        if inside.size:
            first = start + int(inside[0]) if first < 0 else first
            last = start + int(inside[-1])
    if first < 0:
        raise NoGroove("the PMAC log has no groove samples: did the program reach its groove step?")
    return first, last + 1


def measure_profile(rig: Rig, machine: Mapping[str, ArrayF], x_lo_mm: float, x_hi_mm: float) -> tuple[ArrayF, ArrayF]:
    """(x_mm, measured depth µm) of the groove from the machine's final surface."""
    from firmware_sim.profilometer import Talysurf, measure_groove

    p = rig.params
    talysurf = Talysurf(seed=int(p["run.seed"]), tool_radius_um=500.0 * p.f("tool.diameter_mm"))
    surface = {k: machine[k] for k in ("surface_x_mm", "surface_um", "surface_before_um")}
    prof = measure_groove(surface, talysurf, groove_mm=(x_lo_mm, x_hi_mm))
    sel = (prof.x_mm >= x_lo_mm) & (prof.x_mm <= x_hi_mm)
    return prof.x_mm[sel], -prof.z_um[sel]


def column_max(col: LogColumn, start: int = 0, stop: int | None = None) -> float:
    """Maximum of rows ``start`` to ``stop`` of a column, read in blocks (NaN if there are none)."""
    out = float("nan")
    for a, b in row_blocks(col, start, stop):
        m = float(np.max(col.read(a, b)))
        out = m if not out >= m else out  # NaN-safe running maximum
    return out


def groove_blocks(pmac: Mapping[str, ArrayF], i0: int, i1: int, *keys: str) -> Iterator[tuple[ArrayF, ...]]:
    """Rows ``i0`` to ``i1`` of the PMAC's loop-log columns ``keys``, block by block."""
    cols = [column(pmac, k) for k in keys]
    for a, b in row_blocks(cols[0], i0, i1):
        yield tuple(c.read(a, b) for c in cols)


def interp_sorted(x: ArrayF, samples: Iterable[tuple[ArrayF, ArrayF]]) -> ArrayF:
    """``np.interp(x, xp[o], fp[o])``, ``o = np.argsort(xp, kind="stable")``, of samples (xp, fp)
    given in blocks, holding only those that can bracket an ``x``.

    np.interp's value at x depends only on the two sorted samples around it, so the samples
    with ``min(x) <= xp <= max(x)`` (in their order: a stable sort keeps it among equal xp),
    the last of those with the largest xp below and the first of those with the smallest xp
    above give the same values bit for bit: memory of the x range, not of the run.
    """
    lo, hi = float(np.min(x)), float(np.max(x))
    keep_x: list[ArrayF] = []
    keep_f: list[ArrayF] = []
    below: tuple[float, float] | None = None
    above: tuple[float, float] | None = None
    for xb, fb in samples:
        inside = (xb >= lo) & (xb <= hi)
        keep_x.append(xb[inside])
        keep_f.append(fb[inside])
        under = xb < lo
        if under.any():
            v = float(xb[under].max())
            if below is None or v >= below[0]:
                below = (v, float(fb[np.flatnonzero(xb == v)[-1]]))
        over = xb > hi
        if over.any():
            v = float(xb[over].min())
            if above is None or v < above[0]:
                above = (v, float(fb[np.flatnonzero(xb == v)[0]]))
    xs = np.concatenate(keep_x) if keep_x else np.zeros(0)
    fs = np.concatenate(keep_f) if keep_f else np.zeros(0)
    order = np.argsort(xs, kind="stable")
    xs, fs = xs[order], fs[order]
    if below is not None:
        xs, fs = np.concatenate(([below[0]], xs)), np.concatenate(([below[1]], fs))
    if above is not None:
        xs, fs = np.concatenate((xs, [above[0]])), np.concatenate((fs, [above[1]]))
    return np.interp(x, xs, fs)


def run_data(rig: Rig, run: RunOutput) -> RunData:
    """The groove's profile (from the machine's surface and the PMAC's loop log) and the series
    the report plots; every log is read by range or in blocks, never whole (memory does not grow
    with the run: :func:`interp_sorted` keeps only the loop-log samples inside the profile)."""
    pmac = run.logs["pmac"]
    machine = run.logs["machine"]
    i0, i1 = groove_window(pmac)

    # the groove's own coordinate: where the program started it
    x_lo, x_hi = np.inf, -np.inf
    for (xd_m,) in groove_blocks(pmac, i0, i1, "x_desired_m"):
        xd_mm = xd_m * 1e3
        x_lo, x_hi = min(x_lo, float(xd_mm.min())), max(x_hi, float(xd_mm.max()))
    x_mm, measured = measure_profile(rig, machine, x_lo, x_hi)
    # desired x increases along the groove: its stable sort is itself
    desired = interp_sorted(x_mm, ((xd * 1e3, dd * 1e6)
                                   for xd, dd in groove_blocks(pmac, i0, i1, "x_desired_m", "depth_desired_m")))
    enc_depth = interp_sorted(x_mm, ((xe * 1e3, -ze * 1e6)
                                     for xe, ze in groove_blocks(pmac, i0, i1, "x_encoder_m", "z_encoder_m")))
    d = RunData(x_mm, desired, measured, desired - measured, enc_depth, enc_depth - measured)
    daq = run.logs.get("daq", {})
    if "daq_t_s" in daq:
        t = column(daq, "daq_t_s")
        raw = column(daq, "daq_force_n")
        d.forces["raw"] = Series(t, raw, 2 if len(raw.shape) == 2 else None)
        for key, name in (("butter", "daq_butter_n"), ("captured", "daq_captured_n"),
                          ("filtered", "daq_filtered_n")):
            if name in daq:
                d.forces[key] = Series(t, column(daq, name))
    loop_t = column(pmac, "loop_t_s")
    d.forces["pmac_read"] = Series(loop_t, column(pmac, "fz_n"))
    d.forces["pmac_filtered"] = Series(loop_t, column(pmac, "fz_filtered_n"))
    mode = str(rig.params["pmac.compensation"])
    if mode == "pmac-only":
        k_n = _pmac_k_n(rig)
        d.max_predicted_deflection_um = max(float(np.max(fz / k_n * 1e6))
                                            for (fz,) in groove_blocks(pmac, i0, i1, "fz_filtered_n"))
    elif "daq_deflection_um" in daq:
        t_a, t_b = float(loop_t.read(i0, i0 + 1)[0]), float(loop_t.read(i1 - 1, i1)[0])
        j0, j1 = rows_between(column(daq, "daq_t_s"), t_a, t_b)
        if j1 > j0:
            d.max_predicted_deflection_um = column_max(column(daq, "daq_deflection_um"), j0, j1)
    d.bus_load = bus_load_series(rig, run)
    d.bus_load_window_s = bus_load_windows_merged(run.sim_time_s) * (TRAFFIC_WINDOW_NS / 1e9)
    return d


def _pmac_k_n(rig: Rig) -> float:
    from firmware_sim.cutting import normal_stiffness_n_per_m

    p = rig.params
    return normal_stiffness_n_per_m(p.f("pmac.axial_stiffness_n_per_m"), p.f("pmac.radial_stiffness_n_per_m"),
                                    p.f("pmac.tilt_deg"))


#: Points per bus of the bus-load series at most (:func:`bus_load_series`): a run longer
#: than this many 10 ms windows (164 s) has ``k`` adjacent windows merged, ``k`` the smallest
#: that fits, so each point is the mean load over ``k`` · 10 ms. The series' memory is then
#: bounded whatever the run's length; past the bound the plot is coarser, not longer.
BUS_LOAD_POINTS = 1 << 14
#: Rows of a traffic table read at a time by :func:`bus_load_series` (6 int64 columns: 384 KiB).
_TRAFFIC_BLOCK_ROWS = 1 << 13


def bus_load_windows_merged(sim_time_s: float) -> int:
    """How many 10 ms traffic windows make one point of the bus-load series of a run of
    ``sim_time_s`` simulated seconds (1 up to :data:`BUS_LOAD_POINTS` windows)."""
    windows = int(max(0.0, sim_time_s) * 1e9) // TRAFFIC_WINDOW_NS + 1
    return max(1, -(-windows // BUS_LOAD_POINTS))


def bus_load_series(rig: Rig, run: RunOutput) -> dict[str, tuple[ArrayF, ArrayF]]:
    """Load of every bus per window of virtual time, from the frames nodes really sent.

    The window is ``k`` · 10 ms, ``k`` = :func:`bus_load_windows_merged` (1 for a run of up
    to :data:`BUS_LOAD_POINTS` windows): load = Σ count · frame time / window length, at the
    window's middle; windows without frames are left out. Reads each node's traffic table
    (:mod:`bridge.runtime.traffic`) block by block: the memory is at most
    :data:`BUS_LOAD_POINTS` floats per bus and one block, not the table.
    """
    buses = list(rig.harness.buses)
    merged = bus_load_windows_merged(run.sim_time_s)
    points = -(-(int(max(0.0, run.sim_time_s) * 1e9) // TRAFFIC_WINDOW_NS + 1) // merged)
    busy: dict[int, ArrayF] = {}
    frame_s: dict[int, float] = {}  # seconds on the bus of a frame kind: bus, dlc, FD, extended

    def seconds(kind: int) -> float:
        if kind not in frame_s:
            spec, dlc, fd, ext = buses[kind >> 16], (kind >> 2) & 0x3FFF, bool(kind & 2), bool(kind & 1)
            frame_s[kind] = frame_time_s(dlc, fd=fd, extended=ext, brs=fd and spec.data_bitrate > 0,
                                         bitrate=spec.bitrate, data_bitrate=spec.data_bitrate)
        return frame_s[kind]

    for node in run.stats:
        tr = run.traffic.get(node) if run.traffic else None
        if tr is None:
            continue
        cols = {k: column(tr, k) for k in TRAFFIC_COLUMNS}
        for a, b in row_blocks(cols["bus"], rows=_TRAFFIC_BLOCK_ROWS):
            bus, win, dlc, fd, ext, count = (cols[k].read(a, b).astype(np.int64) for k in TRAFFIC_COLUMNS)
            kinds = (bus << 16) | (dlc << 2) | (fd << 1) | ext
            u = np.unique(kinds)
            t = np.array([seconds(int(k)) for k in u])[np.searchsorted(u, kinds)]
            for bi in np.unique(bus).tolist():
                sel = bus == bi
                w = win[sel] // merged
                acc = busy.get(bi)
                if acc is None:
                    acc = np.zeros(points)
                if w.max() >= acc.size:  # a frame stamped after the run's end: one more point
                    acc = np.concatenate((acc, np.zeros(int(w.max()) + 1 - acc.size)))
                np.add.at(acc, w, count[sel] * t[sel])
                busy[bi] = acc
    out: dict[str, tuple[ArrayF, ArrayF]] = {}
    step_s = merged * (TRAFFIC_WINDOW_NS / 1e9)
    for bi, acc in sorted(busy.items()):
        idx = np.flatnonzero(acc)
        out[buses[bi].name] = ((idx + 0.5).astype(np.float64) * step_s, acc[idx] / step_s)
    return out


def peak_to_mean(t_s: LogColumn, f: LogColumn, rpm: float, t_from: float, t_to: float,
                 channel: int | None = None) -> float:
    """Mean over whole revolutions of the per-revolution peak over the mean force.

    Revolution r of the samples with ``t_from <= t < t_to`` holds those with
    ``floor((t − t₀)·rpm/60) = r`` (t₀ the first); only whole revolutions count. Read in
    blocks (the mean is summed block by block: it may differ from one over the whole
    array in the last bits).
    """
    i0, i1 = searchsorted(t_s, t_from, "left"), searchsorted(t_s, t_to, "left")
    if i1 - i0 < 10:
        return float("nan")
    t0 = float(t_s.read(i0, i0 + 1)[0])
    n = int(np.floor((float(t_s.read(i1 - 1, i1)[0]) - t0) * rpm / 60.0))
    if n < 1:
        return float("nan")
    peaks = np.full(n, -np.inf)
    total, count = 0.0, 0
    for a, b in row_blocks(t_s, i0, i1):
        x = f.read(a, b)
        x = x[:, channel] if channel is not None and x.ndim == 2 else x
        rev = np.floor((t_s.read(a, b) - t0) * rpm / 60.0).astype(int)
        keep = rev < n
        np.maximum.at(peaks, rev[keep], x[keep])
        total += float(x[keep].sum())
        count += int(keep.sum())
    if not count or total == 0.0:  # no whole revolution, or no force (the tool cut air)
        return float("nan")
    return float(peaks.mean() / (total / count))


#: The groove's first and last this-many mm are left out of the error metrics: the
#: profilometer's tilt fit and the ball's radius make the ends unrepresentative.
END_MARGIN_MM = 0.2


def core_mask(x_mm: ArrayF) -> npt.NDArray[np.bool_]:
    """Where the error metrics are taken: x more than :data:`END_MARGIN_MM` inside both ends
    (all of x for a groove shorter than twice the margin)."""
    core = (x_mm > x_mm[0] + END_MARGIN_MM) & (x_mm < x_mm[-1] - END_MARGIN_MM)
    return core if core.any() else np.ones(x_mm.shape, dtype=bool)


def error_stats_um(x_mm: ArrayF, error_um: ArrayF) -> tuple[float, float]:
    """(max |e|, rms e) in µm over :func:`core_mask`: the summary's ``max_abs_error_um`` and
    ``rms_error_um``, and what the error plots' legends show."""
    err = error_um[core_mask(x_mm)]
    return float(np.max(np.abs(err))), float(np.sqrt(np.mean(err**2)))


def profile_hash(d: RunData) -> str:
    """The profile hash of a groove run: SHA-256 of x and the measured depth (float64)."""
    return sha256_of_arrays(d.x_mm, d.measured_depth_um)


def summarize(experiment: Named, rig: Rig, run: RunOutput, data: RunData | None = None) -> dict[str, Any]:
    """The run's summary JSON (keys documented in docs/validation.md); ``data``: the run's
    :func:`run_data` if the caller has it already. The logs are read by range and in blocks."""
    d = data if data is not None else run_data(rig, run)
    p = rig.params
    mode = str(p["pmac.compensation"])
    core = core_mask(d.x_mm)
    max_err, rms_err = error_stats_um(d.x_mm, d.error_um)
    max_pred = d.max_predicted_deflection_um
    max_meas = float(np.max(d.measured_deflection_um[core]))
    machine = run.logs["machine"]
    pmac = run.logs["pmac"]
    i0, i1 = groove_window(pmac)
    # where both maxima of the multiplication factor occur: the deepest tenth of the groove
    loop_t = column(pmac, "loop_t_s")
    t_a, t_hi = float(loop_t.read(i0, i0 + 1)[0]), float(loop_t.read(i1 - 1, i1)[0])
    t_lo = t_a + 0.9 * (t_hi - t_a)
    ratio = peak_to_mean(column(machine, "process_t_s"), column(machine, "force_true_n"), p.f("pmac.spindle_rpm"),
                         t_lo, t_hi, channel=2)
    loads = bus_loads(rig.harness)
    frames: dict[str, int] = defaultdict(int)
    for s in run.stats.values():
        for bus, n in s.get("frames_by_bus", {}).items():
            frames[bus] += int(n)
    summary: dict[str, Any] = {
        "experiment": experiment.name,
        "compensation": mode,
        "transport": run.transport.value,
        "seed": int(p["run.seed"]),
        "max_abs_error_um": max_err,
        "rms_error_um": rms_err,
        "max_predicted_deflection_um": max_pred,
        "max_measured_deflection_um": max_meas,
        "multiplication_factor": (max_meas / max_pred) if mode == "pmac-only" and max_pred > 0 else None,
        "force_peak_to_mean": ratio,
        "max_desired_depth_um": float(np.max(d.desired_depth_um)),
        "max_measured_depth_um": float(np.max(d.measured_depth_um)),
        "bus_load": {b.bus.name: {"load": b.load, "frames_per_s": b.frames_per_s, "bits_per_s": b.bits_per_s}
                     for b in loads},
        "frames": dict(frames),
        "faults": sorted({f"{n}: {t}" for n, s in run.stats.items() for _, t in s.get("notes", [])
                          if "fault" in str(t).lower()}),
        "sim_time_s": run.sim_time_s,
        "wall_time_s": run.wall_time_s,
        "profile_sha256": profile_hash(d),
        "logs_sha256": logs_hash(run.logs),
    }
    return summary
