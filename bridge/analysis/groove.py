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
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from bridge.analysis.hashing import logs_hash, sha256_of_arrays
from bridge.rig.config import Rig
from bridge.runtime.node import TRAFFIC_WINDOW_NS
from bridge.runtime.results import RunOutput
from firmware_sim.base import ArrayF
from protocols.busload import bus_loads, frame_time_s
from protocols.errors import HilbridgeError


@dataclass
class RunData:
    """The arrays the report plots and the summary reduces."""

    x_mm: ArrayF
    desired_depth_um: ArrayF
    measured_depth_um: ArrayF
    error_um: ArrayF
    encoder_depth_um: ArrayF
    measured_deflection_um: ArrayF
    forces: dict[str, tuple[ArrayF, ArrayF]] = field(default_factory=dict)
    bus_load: dict[str, tuple[ArrayF, ArrayF]] = field(default_factory=dict)
    predicted_deflection_um: tuple[ArrayF, ArrayF] | None = None


class Named(Protocol):
    """Anything with the experiment's name (an :class:`bridge.experiments.contract.Experiment`)."""

    @property
    def name(self) -> str: ...


class NoGroove(HilbridgeError, ValueError):
    """The run never cut a groove (a program without one, or it stopped before its groove step)."""


def groove_window(pmac: Mapping[str, ArrayF]) -> tuple[int, int]:
    """Index range of the PMAC loop log that was inside the groove step."""
    inside = np.flatnonzero(pmac["in_groove"] > 0.5)
    if inside.size == 0:
        raise NoGroove("the PMAC log has no groove samples: did the program reach its groove step?")
    return int(inside[0]), int(inside[-1]) + 1


def measure_profile(rig: Rig, machine: Mapping[str, ArrayF], x_lo_mm: float, x_hi_mm: float) -> tuple[ArrayF, ArrayF]:
    """(x_mm, measured depth µm) of the groove from the machine's final surface."""
    from firmware_sim.profilometer import Talysurf, measure_groove

    p = rig.params
    talysurf = Talysurf(seed=int(p["run.seed"]), tool_radius_um=500.0 * p.f("tool.diameter_mm"))
    prof = measure_groove(dict(machine), talysurf, groove_mm=(x_lo_mm, x_hi_mm))
    sel = (prof.x_mm >= x_lo_mm) & (prof.x_mm <= x_hi_mm)
    return prof.x_mm[sel], -prof.z_um[sel]


def run_data(rig: Rig, run: RunOutput) -> RunData:
    """The profile, error, deflections, forces and bus load of a groove run (module docstring)."""
    pmac = run.logs["pmac"]
    machine = run.logs["machine"]
    i0, i1 = groove_window(pmac)
    xd_mm = pmac["x_desired_m"][i0:i1] * 1e3
    dd_um = pmac["depth_desired_m"][i0:i1] * 1e6
    # the groove's own coordinate: where the program started it
    x_lo, x_hi = float(xd_mm.min()), float(xd_mm.max())
    x_mm, measured = measure_profile(rig, machine, x_lo, x_hi)
    desired = np.interp(x_mm, xd_mm, dd_um)
    xe_mm = pmac["x_encoder_m"][i0:i1] * 1e3
    ze_um = -pmac["z_encoder_m"][i0:i1] * 1e6
    order = np.argsort(xe_mm, kind="stable")
    enc_depth = np.interp(x_mm, xe_mm[order], ze_um[order])
    d = RunData(x_mm, desired, measured, desired - measured, enc_depth, enc_depth - measured)
    daq = run.logs.get("daq", {})
    if "daq_t_s" in daq:
        t = daq["daq_t_s"]
        raw = daq["daq_force_n"]
        d.forces["raw"] = (t, raw[:, 2] if raw.ndim == 2 else raw)
        for key, name in (("butter", "daq_butter_n"), ("captured", "daq_captured_n"),
                          ("filtered", "daq_filtered_n")):
            if name in daq:
                d.forces[key] = (t, daq[name])
    d.forces["pmac_read"] = (pmac["loop_t_s"], pmac["fz_n"])
    d.forces["pmac_filtered"] = (pmac["loop_t_s"], pmac["fz_filtered_n"])
    mode = str(rig.params["pmac.compensation"])
    if mode == "pmac-only":
        k_n = _pmac_k_n(rig)
        d.predicted_deflection_um = (pmac["loop_t_s"][i0:i1], pmac["fz_filtered_n"][i0:i1] / k_n * 1e6)
    elif "daq_deflection_um" in daq:
        t = daq["daq_t_s"]
        sel = (t >= pmac["loop_t_s"][i0]) & (t <= pmac["loop_t_s"][i1 - 1])
        d.predicted_deflection_um = (t[sel], daq["daq_deflection_um"][sel])
    d.bus_load = bus_load_series(rig, run)
    return d


def _pmac_k_n(rig: Rig) -> float:
    from firmware_sim.cutting import normal_stiffness_n_per_m

    p = rig.params
    return normal_stiffness_n_per_m(p.f("pmac.axial_stiffness_n_per_m"), p.f("pmac.radial_stiffness_n_per_m"),
                                    p.f("pmac.tilt_deg"))


def bus_load_series(rig: Rig, run: RunOutput) -> dict[str, tuple[ArrayF, ArrayF]]:
    """Load of every bus per 10 ms window of virtual time, from the frames nodes really sent."""
    windows: dict[str, dict[int, float]] = defaultdict(lambda: defaultdict(float))
    for stats in run.stats.values():
        for bus, win, dlc, fd, ext, count in stats.get("traffic", []):
            spec = rig.harness.bus(bus)
            t = frame_time_s(int(dlc), fd=bool(fd), extended=bool(ext), brs=bool(fd) and spec.data_bitrate > 0,
                             bitrate=spec.bitrate, data_bitrate=spec.data_bitrate)
            windows[bus][int(win)] += count * t
    out: dict[str, tuple[ArrayF, ArrayF]] = {}
    w_s = TRAFFIC_WINDOW_NS / 1e9
    for bus, wins in windows.items():
        idx = np.array(sorted(wins))
        busy = np.array([wins[i] for i in idx])
        out[bus] = ((idx + 0.5) * w_s, busy / w_s)
    return out


def peak_to_mean(t_s: ArrayF, f: ArrayF, rpm: float, t_from: float, t_to: float) -> float:
    """Mean over whole revolutions of the per-revolution peak over the mean force."""
    sel = (t_s >= t_from) & (t_s < t_to)
    t, x = t_s[sel], f[sel]
    if len(t) < 10:
        return float("nan")
    rev = np.floor((t - t[0]) * rpm / 60.0).astype(int)
    n = rev.max()
    if n < 1:
        return float("nan")
    keep = rev < n
    peaks = np.array([x[keep][rev[keep] == r].max() for r in range(n)])
    return float(peaks.mean() / x[keep].mean())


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
    :func:`run_data` if the caller has it already."""
    d = data if data is not None else run_data(rig, run)
    p = rig.params
    mode = str(p["pmac.compensation"])
    core = core_mask(d.x_mm)
    max_err, rms_err = error_stats_um(d.x_mm, d.error_um)
    max_pred = float(np.max(d.predicted_deflection_um[1])) if d.predicted_deflection_um is not None else float("nan")
    max_meas = float(np.max(d.measured_deflection_um[core]))
    machine = run.logs["machine"]
    pmac = run.logs["pmac"]
    i0, i1 = groove_window(pmac)
    # where both maxima of the multiplication factor occur: the deepest tenth of the groove
    t_lo = float(pmac["loop_t_s"][i0]) + 0.9 * (float(pmac["loop_t_s"][i1 - 1]) - float(pmac["loop_t_s"][i0]))
    ratio = peak_to_mean(machine["process_t_s"], machine["force_true_n"][:, 2], p.f("pmac.spindle_rpm"),
                         t_lo, float(pmac["loop_t_s"][i1 - 1]))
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
