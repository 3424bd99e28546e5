"""Regenerate the validation document: the thesis side by side with the emulator, over seeds.

    python tools/validate.py --seeds 10                 # every run at seeds 1..10 -> out/validation/
    python tools/validate.py --seeds 10 --write-docs    # ... and docs/validation.md, docs/img/
    python tools/validate.py --seeds 2 --only lin_none lin_defl
    python tools/validate.py --seeds 10 --workers 2 --out out/validation

Each run goes through the same code path as ``hilbridge run … --transport direct --seed S`` (every
transport gives the same logs bit for bit; this is the fastest);
its metrics (computed here from the devices' logs) are cached per seed and run in ``--out``,
keyed by a fingerprint of the simulator's source, so a cached result from other code is rerun.
Every row of the document is measured at every seed and shown as the mean and the range;
a target is met when the mean meets it and at least 80 % of the seeds do. The document and
its plots (from the first seed) go to ``--out``/doc unless ``--write-docs``.
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

#: bump when a metric computed in :func:`run_one` changes (cached results are then rerun)
METRICS_VERSION = 3
#: share of the seeds that must meet a target (besides the mean)
SEED_QUORUM = 0.8

DROPOUT = {"process.dropout_start_s": 8.0, "process.dropout_duration_s": 0.4}
NOFILTER = {"pmac.daq_filter_enabled": False, "daq.filter_enabled": False}
NOFORM = {"workpiece.form_pv_um": 0.0}
#: the part 0.5 mm below where the program thinks it is: the §5.6.2 non-cutting runs
AIR = {"workpiece.z_offset_um": -500.0}
#: an isotropic tool (k_r = k_a) with the same normal stiffness: no feed-force coupling
ISOTROPIC = {"tool.radial_stiffness_n_per_m": 1_421_000.0}
SOFT = {"tool.stiffness_source": "custom", "tool.true_stiffness_n_per_m": 227_560.0}
FAST = {"spindle.speed_rpm": 20_000, "pmac.spindle_rpm": 20_000}
#: the PMAC's eq. 7 filter at α = 0.9 (τ = 12 ms at 752 Hz) instead of 0.99 (τ = 0.13 s)
FAST_FILTER = {"pmac.alpha": 0.9}
TOOL2 = {"machine.tool_instance": 2}
#: equal flutes: no runout, so the peak force and the groove come from the same pass shape
NO_RUNOUT = {"tool.runout_um": 0.0}
#: a z slide the cutting force cannot move (100× the assumed 100 kg): no load for the servo to hold
HEAVY_Z = {"axis.z.mass_kg": 10_000.0}


@dataclass(frozen=True)
class RunSpec:
    """One validation run: experiment, compensation, parameter values, duration (None: the program's)."""

    experiment: str
    compensation: str
    values: Mapping[str, Any] = field(default_factory=dict)
    duration_s: float | None = None

    def command(self) -> str:
        sets = " ".join(f"--set {k}={_cli(v)}" for k, v in self.values.items())
        dur = f" --duration {self.duration_s:g}" if self.duration_s else ""
        comp = f" --compensation {self.compensation}" if self.compensation != "none" else ""
        return f"hilbridge run {self.experiment}{comp}{dur}{' ' + sets if sets else ''}"


def _cli(v: Any) -> str:
    """A --set value as a user would type it: true/false, 1421000 (not 1.421e+06), 0.4."""
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return str(int(v)) if v.is_integer() and abs(v) < 1e15 else repr(v)
    return str(v)


RUNS: dict[str, RunSpec] = {
    "lin_none": RunSpec("linear-groove", "none"),
    "lin_pmaconly": RunSpec("linear-groove", "pmac-only"),
    "lin_pmaconly_iso": RunSpec("linear-groove", "pmac-only", ISOTROPIC),
    "lin_pmaconly_back": RunSpec("linear-groove", "pmac-only", {"tool.tilt_azimuth_deg": 180.0}),
    "lin_defl": RunSpec("linear-groove", "deflection"),
    "lin_defl_improved": RunSpec("linear-groove", "deflection", {"daq.capture": "improved"}),
    "lin_defl_dropout": RunSpec("linear-groove", "deflection", DROPOUT),
    "lin_depth": RunSpec("linear-groove", "depth"),
    "lin_depth_nofilter": RunSpec("linear-groove", "depth", {"pmac.daq_filter_enabled": False}),
    "lin_depth_nofilter_dropout": RunSpec("linear-groove", "depth", {"pmac.daq_filter_enabled": False, **DROPOUT}),
    "sine1_none": RunSpec("sine-groove-1", "none"),
    "sine1_defl": RunSpec("sine-groove-1", "deflection"),
    "sine1_defl_nofilter": RunSpec("sine-groove-1", "deflection", NOFILTER),
    "sine1_defl_noform": RunSpec("sine-groove-1", "deflection", NOFORM),
    "sine2_none": RunSpec("sine-groove-2", "none"),
    "sine2_defl": RunSpec("sine-groove-2", "deflection"),
    "sine2_defl_nofilter": RunSpec("sine-groove-2", "deflection", NOFILTER),
    "sine2_defl_noform": RunSpec("sine-groove-2", "deflection", NOFORM),
    "air_lin": RunSpec("linear-groove", "none", AIR),
    "air_sine2": RunSpec("sine-groove-2", "none", AIR),
    "lin_depthpmac": RunSpec("linear-groove", "depth-pmac"),
    "lin_depthpmac_fast": RunSpec("linear-groove", "depth-pmac", FAST_FILTER),
    "lin_depthpmac_fast_dropout": RunSpec("linear-groove", "depth-pmac", {**FAST_FILTER, **DROPOUT}),
    "touch_depthpmac_0.1": RunSpec("linear-groove", "depth-pmac", {"pmac.program": "touch-off-groove"}, 4.0),
    "touch_depthpmac_1": RunSpec("linear-groove", "depth-pmac", {"pmac.program": "touch-off-groove",
                                                                 "pmac.touch_off_threshold_n": 1.0}, 4.0),
    "touch_depthpmac_fast_1": RunSpec("linear-groove", "depth-pmac", {"pmac.program": "touch-off-groove",
                                                                      "pmac.touch_off_threshold_n": 1.0,
                                                                      **FAST_FILTER}, 4.0),
    "lin_defl_tool2": RunSpec("linear-groove", "deflection", TOOL2),
    "sine1_defl_tool2": RunSpec("sine-groove-1", "deflection", TOOL2),
    "sine2_defl_tool2": RunSpec("sine-groove-2", "deflection", TOOL2),
    "lin_defl_norunout": RunSpec("linear-groove", "deflection", NO_RUNOUT),
    "lin_defl_improved_norunout": RunSpec("linear-groove", "deflection", {"daq.capture": "improved", **NO_RUNOUT}),
    "lin_none_heavy": RunSpec("linear-groove", "none", HEAVY_Z),
    "lin_defl_heavy": RunSpec("linear-groove", "deflection", HEAVY_Z),
    "lin_none_soft": RunSpec("linear-groove", "none", SOFT),
    "lin_none_20krpm": RunSpec("linear-groove", "none", FAST, 4.0),
    # the seeded surface form (Fig. 40) removed: what of a row's spread over the seeds it carries
    "lin_pmaconly_noform": RunSpec("linear-groove", "pmac-only", NOFORM),
    "lin_none_noform": RunSpec("linear-groove", "none", NOFORM),
    "lin_defl_noform": RunSpec("linear-groove", "deflection", NOFORM),
    "lin_none_soft_noform": RunSpec("linear-groove", "none", {**SOFT, **NOFORM}),
    "lin_none_10krpm_short": RunSpec("linear-groove", "none", {}, 4.0),
}
#: touch-off contact forces (N) the depth-law start transient is shown at (thesis: about 0.1 N)
TOUCH_N = (0.1, 0.5, 1.0, 2.0)
for _n in TOUCH_N:
    RUNS[f"touch_depth_{_n:g}"] = RunSpec("linear-groove", "depth", {
        "pmac.program": "touch-off-groove", "pmac.touch_off_threshold_n": _n, "pmac.daq_filter_enabled": False}, 4.0)
SAMPLE_RATES = (752, 1504, 2273, 5000, 10_000)
for _hz in SAMPLE_RATES:
    # improved capture: a window of exactly one revolution, so only the sampling differs
    RUNS[f"rate_defl_{_hz}"] = RunSpec("linear-groove", "deflection", {"daq.sample_hz": _hz, "daq.capture": "improved"})


#: the feed-drive rig's own modules: no groove run imports them
FEED_DRIVE_SOURCES = ("firmware_sim/cascade.py", "firmware_sim/feed_drive.py", "firmware_sim/trajectory.py",
                      "bridge/analysis/feed_drive.py", "protocols/feed_drive_wires.py")


def code_fingerprint() -> str:
    """SHA-256 (12 hex) of the simulator's source (less :data:`FEED_DRIVE_SOURCES`) and
    :data:`METRICS_VERSION`."""
    h = hashlib.sha256(f"metrics {METRICS_VERSION}".encode())
    for pkg in ("firmware_sim", "protocols", "bridge"):
        for f in sorted((REPO / pkg).rglob("*.py")):
            rel = f.relative_to(REPO).as_posix()
            if rel in FEED_DRIVE_SOURCES:
                continue
            h.update(rel.encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:12]


# --- one run -------------------------------------------------------------------------------------


def _window(pm: Mapping[str, np.ndarray]) -> tuple[float, float, float]:
    """(groove start, start of its deepest tenth, groove end) in s of the PMAC loop log."""
    ig = np.flatnonzero(pm["in_groove"] > 0.5)
    t_a, t_b = float(pm["loop_t_s"][ig[0]]), float(pm["loop_t_s"][ig[-1]])
    return t_a, t_a + 0.9 * (t_b - t_a), t_b


def _strongest_line_hz(t_s: np.ndarray, f: np.ndarray, t_from: float, t_to: float) -> float:
    """Frequency (Hz) of the strongest line of ``f`` over [t_from, t_to) above 20 Hz (Hann window)."""
    seg = (t_s >= t_from) & (t_s < t_to)
    x = f[seg] - f[seg].mean()
    dt = float(np.median(np.diff(t_s[seg])))
    spec = np.abs(np.fft.rfft(x * np.hanning(x.size)))
    freqs = np.fft.rfftfreq(x.size, dt)
    band = freqs > 20.0
    return float(freqs[band][np.argmax(spec[band])])


def run_metrics(rig: Any, out: Any, d: Any) -> dict[str, Any]:
    """Everything a validation row reads, measured from one run's logs (see the row definitions)."""
    from bridge.analysis.correlation import cross_correlation_table, time_of_x

    m, daq, pm = out.logs["machine"], out.logs["daq"], out.logs["pmac"]
    rpm = float(rig.params["spindle.speed_rpm"])
    t_a, t_lo, t_b = _window(pm)
    x: dict[str, Any] = {}
    # captured peak vs the true per-revolution peak, over the deepest tenth of the groove
    t_true, f_true = m["process_t_s"], m["force_true_n"][:, 2]
    sel = (t_true >= t_lo) & (t_true <= t_b)
    rev = np.floor((t_true[sel] - t_lo) * rpm / 60).astype(int)
    x["true_peak_n"] = float(np.mean([f_true[sel][rev == r].max() for r in range(int(rev.max()))]))
    x["true_mean_n"] = float(np.mean(f_true[sel]))
    sel_d = (daq["daq_t_s"] >= t_lo) & (daq["daq_t_s"] <= t_b)
    x["daq_captured_n"] = float(np.mean(daq["daq_captured_n"][sel_d]))
    sel_p = (pm["loop_t_s"] >= t_lo) & (pm["loop_t_s"] <= t_b)
    fz_p = pm["fz_n"][sel_p]
    # what a maximum-hold over the PMAC's own loop-rate samples would read (one revolution window)
    n_rev = max(1, round(float(rig.params["pmac.loop_hz"]) * 60 / rpm))
    holds = [fz_p[i:i + n_rev].max() for i in range(0, len(fz_p) - n_rev, n_rev)]
    x["pmac_hold_n"] = float(np.mean(holds)) if holds else float("nan")
    x["pmac_filtered_n"] = float(np.mean(pm["fz_filtered_n"][sel_p]))
    # per-flute forces at the slot bottom from the pass log (same window)
    pt, pf, fl = m["pass_t_s"], m["pass_force_n"], m["pass_flute"]
    win = (pt >= t_lo) & (pt <= t_b)
    flutes = int(rig.params["tool.flutes"])
    x["flute_force_n"] = [float(np.mean(pf[win & (fl == j)])) if np.any(win & (fl == j)) else 0.0
                          for j in range(flutes)]
    x["flute_deflection_um"] = [float(np.mean(m["pass_deflection_um"][win & (fl == j)]))
                                if np.any(win & (fl == j)) else 0.0 for j in range(flutes)]
    x["flute_bottom_um"] = [float(np.mean((m["pass_bottom_um"] - m["pass_z_um"])[win & (fl == j)]))
                            if np.any(win & (fl == j)) else float("nan") for j in range(flutes)]
    # the z deflection beyond F_z/k: the feed force's share through the tool's cross-compliance
    k_true = float(m["tool_stiffness_n_per_m"][0])
    ok = win & (pf > 0.1)
    x["feed_force_lift"] = float(np.mean(m["pass_deflection_um"][ok] / (pf[ok] * 1e6 / k_true)) - 1.0) \
        if ok.any() else float("nan")
    top = max(x["flute_force_n"])
    x["flutes_cutting"] = int(sum(f > 0.05 * top for f in x["flute_force_n"])) if top > 0 else 0
    # tooth-pass line of the true z force (after the first second), any frequency above 20 Hz
    x["force_line_hz"] = _strongest_line_hz(t_true, f_true, min(1.0, t_a + 0.5), min(t_b, 4.0))
    # feed per tooth: x travel between consecutive tooth passes in the groove (the pass log)
    in_g = (pt >= t_a + 0.5) & (pt <= t_b)
    x["feed_per_tooth_um"] = float(np.median(np.diff(m["pass_x_um"][in_g]))) if in_g.sum() > 2 else float("nan")
    x["mean_fz_n"] = float(np.mean(f_true[(t_true >= t_a + 0.5) & (t_true <= t_b)]))
    # predicted depth: retraction in the groove's first second, plunge during a drop-out
    t, enc, want = pm["loop_t_s"], -pm["z_encoder_m"] * 1e6, pm["depth_desired_m"] * 1e6
    ing = want > 0
    t0 = float(t[ing][0]) if ing.any() else t_a
    early = (t >= t0) & (t < t0 + 1.0)
    x["back_um"] = float(max(0.0, enc[early][0] - np.min(enc[early]))) if early.any() else float("nan")
    drop = (t >= DROPOUT["process.dropout_start_s"]) & (
        t < DROPOUT["process.dropout_start_s"] + DROPOUT["process.dropout_duration_s"] + 0.3)
    x["plunge_um"] = float(np.max(enc[drop] - want[drop])) if drop.any() else float("nan")
    # z following error (programmed − encoder) inside the groove: the axis's own transients
    g = (t >= t_a) & (t <= t_b)
    zf = pm["z_ferr_m"][g] * 1e6
    x["z_ferr_max_um"] = float(np.max(np.abs(zf)))
    x["z_ferr_rms_um"] = float(np.sqrt(np.mean(zf**2)))
    # the groove's deflection per newton of captured force along x (a regression over the groove)
    core = d.desired_depth_um > 20.0
    if core.sum() > 10 and "captured" in d.forces:
        tc, fc = d.forces["captured"].read()
        f_x = np.interp(time_of_x(pm, d.x_mm[core]), tc, fc)
        x["deflection_per_captured_n_um"] = float(np.polyfit(f_x, d.measured_deflection_um[core], 1)[0])
    else:
        x["deflection_per_captured_n_um"] = float("nan")
    x["correlation"] = {row.key: row.r for row in cross_correlation_table(rig, d, out.logs)}
    # Tables 4/5's raw and Butterworth-filtered force on the profile grid: their spread at the grid
    # points, and the correlation of their per-revolution means (the trend without the pulse train)
    prof = -d.measured_depth_um
    t_x = time_of_x(pm, d.x_mm)
    td = daq["daq_t_s"]
    inside = (t_x >= td[0]) & (t_x <= td[-1])
    per_rev = max(1, round(float(rig.params["daq.sample_hz"]) * 60.0 / rpm))
    for key, sig in (("raw", daq["daq_force_n"][:, 2]), ("butter", daq["daq_butter_n"])):
        n = sig.size // per_rev * per_rev
        rev_mean = np.repeat(sig[:n].reshape(-1, per_rev).mean(axis=1), per_rev)
        on_grid = np.interp(t_x, td, sig)
        x[f"{key}_grid_std_n"] = float(np.std(on_grid[inside]))
        x[f"{key}_rev_mean_r"] = float(np.corrcoef(prof[inside], np.interp(t_x, td[:n], rev_mean)[inside])[0, 1])
    # where along the groove the largest error is (mm from its start), and the error at its end
    err = d.error_um
    x["x_max_error_mm"] = float(d.x_mm[int(np.argmax(np.abs(err)))] - d.x_mm[0])
    x["end_error_um"] = float(err[-1])
    return x


def run_one(name: str, seed: int, out_dir: str, fingerprint: str, keep_arrays: bool) -> dict[str, Any]:
    """One run (in a worker process): its summary and metrics, cached as JSON (arrays for the plots)."""
    from bridge.analysis.groove import run_data, summarize
    from bridge.experiments.registry import EXPERIMENTS, experiment_rig
    from bridge.rig.orchestrate import run_rig
    from bridge.transports.busmap import Transport

    spec = RUNS[name]
    rig = experiment_rig(spec.experiment, compensation=spec.compensation, values=dict(spec.values),
                         duration_s=spec.duration_s, seed=seed)
    t0 = time.perf_counter()
    out = run_rig(rig, Transport.DIRECT)
    summary = summarize(EXPERIMENTS[spec.experiment], rig, out)
    summary["wall_time_s"] = time.perf_counter() - t0
    d = run_data(rig, out)
    extra = run_metrics(rig, out, d)
    folder = Path(out_dir) / f"s{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    if keep_arrays:
        m, daq, pm = out.logs["machine"], out.logs["daq"], out.logs["pmac"]
        np.savez(folder / f"{name}.npz", x_mm=d.x_mm, desired=d.desired_depth_um, measured=d.measured_depth_um,
                 error=d.error_um, t_pmac=pm["loop_t_s"], z_enc_um=-pm["z_encoder_m"] * 1e6,
                 z_ferr_um=pm["z_ferr_m"] * 1e6, depth_desired_um=pm["depth_desired_m"] * 1e6,
                 t_daq=daq["daq_t_s"][::10], daq_captured=daq["daq_captured_n"][::10],
                 daq_filtered=daq["daq_filtered_n"][::10], t_true=m["process_t_s"][::5],
                 f_true=m["force_true_n"][::5, 2])
    result = {"name": name, "seed": seed, "fingerprint": fingerprint, "experiment": spec.experiment,
              "compensation": spec.compensation, "values": dict(spec.values), "duration_s": spec.duration_s,
              "summary": summary, "extra": extra}
    (folder / f"{name}.json").write_text(json.dumps(result, indent=1, default=float))
    return result


#: results[seed][run name] -> the run's JSON
Results = dict[int, dict[str, dict[str, Any]]]


def run_all(names: Sequence[str], seeds: Sequence[int], out: Path, workers: int, *, cached_only: bool = False
            ) -> Results:
    """Every (run, seed), from the cache where its fingerprint matches, else run in a process pool
    (``cached_only``: only what the cache holds)."""
    fp = code_fingerprint()
    results: Results = {s: {} for s in seeds}
    todo: list[tuple[str, int]] = []
    # run by run, each over every seed: a run's rows are complete before the next run starts
    for n in names:
        for s in seeds:
            f = out / f"s{s}" / f"{n}.json"
            cached = json.loads(f.read_text()) if f.exists() else None
            if cached is not None and cached.get("fingerprint") == fp and (
                    s != seeds[0] or (out / f"s{s}" / f"{n}.npz").exists()):
                results[s][n] = cached
            else:
                todo.append((n, s))
    if todo and cached_only:
        print(f"{len(todo)} of {len(todo) + sum(map(len, results.values()))} runs not cached: left out", file=sys.stderr)
    elif todo:
        from tqdm import tqdm

        with ProcessPoolExecutor(workers) as pool, tqdm(total=len(todo), desc="validation runs") as bar:
            futs = {pool.submit(run_one, n, s, str(out), fp, s == seeds[0]): (n, s) for n, s in todo}
            for fut in as_completed(futs):
                n, s = futs[fut]
                try:
                    results[s][n] = fut.result()
                except Exception as exc:  # one broken run leaves its rows out, not the whole document
                    print(f"run {n} at seed {s} failed: {type(exc).__name__}: {exc}", file=sys.stderr)
                bar.update()
    return results


# --- statistics over seeds -----------------------------------------------------------------------

Quantities = dict[str, float]


class Spread:
    """Per-seed values of named quantities: mean, range and formatting."""

    def __init__(self, per_seed: Sequence[Quantities]) -> None:
        self.per_seed = list(per_seed)
        keys = self.per_seed[0].keys() if self.per_seed else ()
        self.mean: Quantities = {k: float(np.mean([q[k] for q in self.per_seed])) for k in keys}
        self.lo: Quantities = {k: float(np.min([q[k] for q in self.per_seed])) for k in keys}
        self.hi: Quantities = {k: float(np.max([q[k] for q in self.per_seed])) for k in keys}

    @property
    def n(self) -> int:
        return len(self.per_seed)

    def f(self, key: str, digits: int = 1, unit: str = "", scale: float = 1.0) -> str:
        """'mean (lo–hi) unit' of one quantity."""
        m, lo, hi = (scale * v[key] for v in (self.mean, self.lo, self.hi))
        u = f" {unit}" if unit else ""
        if self.n == 1 or f"{lo:.{digits}f}" == f"{hi:.{digits}f}":
            return f"{m:.{digits}f}{u}"
        return f"{m:.{digits}f} ({lo:.{digits}f}–{hi:.{digits}f}){u}"


@dataclass(frozen=True)
class Row:
    """One row of the validation table.

    ``measure`` reads one seed's results and returns named quantities; ``show`` writes the
    emulator column from their :class:`Spread`; ``judge`` (None: a measurement with no target)
    decides the target for one set of quantities — applied to the mean and to every seed;
    ``why_not`` says, from the runs, what keeps the target from being met where it is not.
    """

    quantity: str
    thesis: str
    target: str
    command: str
    needs: tuple[str, ...]
    measure: Callable[[Mapping[str, Mapping[str, Any]]], Quantities]
    show: Callable[[Spread], str]
    judge: Callable[[Mapping[str, float]], bool] | None = None
    why_not: Callable[[Results], str] | None = None


@dataclass
class Verdict:
    spread: Spread
    on_mean: bool | None
    seeds_ok: int

    @property
    def met(self) -> bool | None:
        if self.on_mean is None:
            return None
        return self.on_mean and self.seeds_ok >= math.ceil(SEED_QUORUM * self.spread.n)


def evaluate(row: Row, results: Results) -> Verdict | None:
    seeds = [s for s in results if all(n in results[s] for n in row.needs)]
    if not seeds:
        return None
    per = [row.measure(results[s]) for s in seeds]
    sp = Spread(per)
    if row.judge is None:
        return Verdict(sp, None, 0)
    return Verdict(sp, bool(row.judge(sp.mean)), sum(bool(row.judge(q)) for q in per))


def _s(r: Mapping[str, Any], key: str) -> float:
    v = r["summary"][key]
    return float("nan") if v is None else float(v)


def _e(r: Mapping[str, Any], key: str) -> float:
    return float(r["extra"][key])


def _err(R: Mapping[str, Mapping[str, Any]], n: str) -> float:
    return _s(R[n], "max_abs_error_um")


def cmd(name: str) -> str:
    return RUNS[name].command()


def _over(results: Results, fn: Callable[[Mapping[str, Mapping[str, Any]]], float], *needs: str,
          digits: int = 1, unit: str = "") -> str:
    """'mean (lo–hi) unit' of one number over the seeds that have the runs ``needs``."""
    sp = _across(results, lambda R: {"v": fn(R)}, needs)
    return "n/a" if sp is None else sp.f("v", digits, unit)


def _count(results: Results, ok: Callable[[Mapping[str, Mapping[str, Any]]], bool], *needs: str) -> str:
    """'k of n seeds' for which ``ok`` holds."""
    seeds = [s for s in results if all(n in results[s] for n in needs)]
    return f"{sum(bool(ok(results[s])) for s in seeds)} of {len(seeds)} seeds"


def _ptm(R: Mapping[str, Mapping[str, Any]], run: str) -> float:
    """Peak-to-mean of the machine's own F_z (deepest tenth of the slot), one run."""
    return _e(R[run], "true_peak_n") / _e(R[run], "true_mean_n")


def _ratio(R: Mapping[str, Mapping[str, Any]], run: str) -> float:
    """Multiplication factor over the peak-to-mean of the machine's own F_z, one run."""
    return _s(R[run], "multiplication_factor") / _ptm(R, run)


def _per_n(R: Mapping[str, Mapping[str, Any]], soft: str, base: str) -> float:
    return _e(R[soft], "deflection_per_captured_n_um") / _e(R[base], "deflection_per_captured_n_um")


def _red(R: Mapping[str, Mapping[str, Any]], comp: str, base: str) -> float:
    return 100 * (1 - _err(R, comp) / _err(R, base))


def _tau_s(values: Mapping[str, Any] | None = None) -> float:
    """Time constant (s) of the PMAC's eq. 7 filter y_k = α·y_k−1 + (1 − α)·x_k at its loop rate:
    τ = T·α/(1 − α), T = 1/loop rate (the rig's defaults, overridden by ``values``)."""
    from firmware_sim.pmac import Pmac

    p = Pmac.default_params(dict(values or {}))
    a = p.f("pmac.alpha")
    return a / (1 - a) / p.f("pmac.loop_hz")


def _lag_deg(tau_s: float, w_rad_s: float) -> float:
    """Phase lag (deg) of a first-order lag τ at ω: atan(ω·τ)."""
    return math.degrees(math.atan(w_rad_s * tau_s))


def _sine_w_rad_s() -> dict[str, float]:
    """The sine programs' angular frequencies in time (rad/s): one and two periods over the
    groove's length at the programs' feed (firmware_sim.motion's defaults)."""
    from firmware_sim.motion import FEED_MM_PER_MIN, GROOVE_LENGTH_MM

    groove_s = GROOVE_LENGTH_MM / FEED_MM_PER_MIN * 60.0
    return {"sine1": 2 * math.pi / groove_s, "sine2": 4 * math.pi / groove_s}


# --- why a target is not met: each from the runs, the rerun without the cause beside it ---------

def _why_ptm(res: Results) -> str:
    below = 100 * (1 - _m(res, lambda R: _ratio(R, "lin_pmaconly_noform"), "lin_pmaconly_noform"))
    return ("the factor is a groove measurement and carries the seeded surface form's height, the "
            "peak-to-mean is a force measurement and does not: factor over peak-to-mean "
            f"{_over(res, lambda R: _ratio(R, 'lin_pmaconly'), 'lin_pmaconly', digits=2)} with the form, "
            f"{_over(res, lambda R: _ratio(R, 'lin_pmaconly_noform'), 'lin_pmaconly_noform', digits=2)} without it "
            f"(`{cmd('lin_pmaconly_noform')}`). Even without the form the factor sits {below:.0f} % below the "
            "peak-to-mean, because the groove's bottom is left by the flute with the smaller force while the "
            "peak is the other flute's (the first point of the reading below).")


def _why_uncomp(res: Results) -> str:
    low = _m(res, lambda R: _err(R, "lin_none_noform"), "lin_none_noform") < 27.5
    return (f"without the surface form the error is {_over(res, lambda R: _err(R, 'lin_none_noform'), 'lin_none_noform', unit='µm')} "
            f"(`{cmd('lin_none_noform')}`): the emulated cut pushes {'less' if low else 'more'} hard than the "
            "thesis's (the second point of the reading below). The seeded form adds or takes a few µm, and takes "
            f"{_count(res, lambda R: not 20 <= _err(R, 'lin_none') <= 35, 'lin_none')} outside 20–35 µm.")


def _why_defl(res: Results) -> str:
    return (f"without the surface form compensation removes {_over(res, lambda R: _red(R, 'lin_defl_noform', 'lin_none_noform'), 'lin_defl_noform', 'lin_none_noform', digits=0, unit='%')} "
            f"(`{cmd('lin_defl_noform')}`, "
            f"{_count(res, lambda R: _red(R, 'lin_defl_noform', 'lin_none_noform') >= 80, 'lin_defl_noform', 'lin_none_noform')} "
            "at ≥ 80 %): the seeds that miss are missed by the form, whose height the force-based prediction "
            "cannot see.")


def _why_depth_nofilter(res: Results) -> str:
    return ("the emulator's depth law removes more than the thesis's one surviving run did "
            f"({_over(res, lambda R: _red(R, 'lin_depth_nofilter', 'lin_none'), 'lin_depth_nofilter', 'lin_none', digits=0, unit='%')} "
            "against 43 %), so the target's upper bound, not its lower, is missed. The thesis does not say what "
            "limited its run; the emulator has no second source of depth error besides the form and the force "
            "prediction, so its 43 % is not reproduced.")


def _why_depthpmac(res: Results) -> str:
    return (f"the eq. 7 filter (τ = {_tau_s():.2f} s) sits inside the z position loop: the loop oscillates with a "
            "growing amplitude and ends in following-error faults at "
            f"{_count(res, lambda R: len(R['lin_depthpmac']['summary']['faults']) > 0, 'lin_depthpmac')}; with the "
            f"{_tau_s() / _tau_s(FAST_FILTER):.0f} times faster filter it survives ({_over(res, lambda R: _err(R, 'lin_depthpmac_fast'), 'lin_depthpmac_fast', unit='µm')}, "
            "the next row). That ~34 of the thesis's ~35 runs were not acceptable agrees with an unstable loop; its "
            "one acceptable run's 14 → 8 µm does not come out.")


def _why_touch_pmac(res: Results) -> str:
    return ("on the PMAC chain the predicted depth is the filtered mean F_z × 2.90, and behind the "
            f"τ = {_tau_s():.2f} s filter it lags the groove's ramp from the first pass, so it never leads the "
            "desired depth and the loop has nothing to back away from. The rerun with the "
            f"{_tau_s() / _tau_s(FAST_FILTER):.0f} times faster filter (τ = {1e3 * _tau_s(FAST_FILTER):.0f} ms) backs away "
            f"{_over(res, lambda R: _e(R['touch_depthpmac_fast_1'], 'back_um'), 'touch_depthpmac_fast_1', digits=2, unit='µm')} "
            f"at 1 N (`{cmd('touch_depthpmac_fast_1')}`), the DAQ chain "
            f"{_over(res, lambda R: _e(R['touch_depth_1'], 'back_um'), 'touch_depth_1', digits=2, unit='µm')}.")


def _why_sine1(res: Results) -> str:
    return ("without the surface form the one-period sine ends at "
            f"{_over(res, lambda R: _err(R, 'sine1_defl_noform'), 'sine1_defl_noform', unit='µm')} and the slot at "
            f"{_over(res, lambda R: _err(R, 'lin_defl_noform'), 'lin_defl_noform', unit='µm')}: the emulator has no "
            "source of error that the sine profile adds besides the filters' lag "
            f"({_lag_deg(_tau_s(), _sine_w_rad_s()['sine1']):.0f}° at {_sine_w_rad_s()['sine1']:.2f} rad/s, the rows "
            "below) and the z axis, which tracks the profile within a fraction of a µm (the z-transient rows). "
            "The thesis's larger sine errors come from z-axis transients that cannot be identified from the "
            "surviving text (§5.6.2; Figs. 50–51 are captions only), so whether the sine beats the slot is "
            "decided here by the seeded form.")


def _why_capture(res: Results) -> str:
    return ("under runout the groove is left by the flute with the smaller force while both captures read the "
            "larger peak (the reading below); with equal flutes the improved capture is better at "
            f"{_count(res, lambda R: _err(R, 'lin_defl_improved_norunout') < _err(R, 'lin_defl_norunout'), 'lin_defl_norunout', 'lin_defl_improved_norunout')} "
            "(the next row), as Fig. 47 shows.")


def _why_soft(res: Results) -> str:
    return ("without the surface form the ratio is "
            f"{_over(res, lambda R: _per_n(R, 'lin_none_soft_noform', 'lin_none_noform'), 'lin_none_soft_noform', 'lin_none_noform', digits=2)} "
            f"(`{cmd('lin_none_soft_noform')}`, "
            f"{_count(res, lambda R: abs(_per_n(R, 'lin_none_soft_noform', 'lin_none_noform') - 2) <= 0.2, 'lin_none_soft_noform', 'lin_none_noform')} "
            "within ×2 ± 10 %): the form is height along x that is not force, and it moves the regression's "
            "slope (the stiff tool's slope "
            f"{_over(res, lambda R: _e(R['lin_none'], 'deflection_per_captured_n_um'), 'lin_none', digits=2, unit='µm/N')} "
            "with the form, "
            f"{_over(res, lambda R: _e(R['lin_none_noform'], 'deflection_per_captured_n_um'), 'lin_none_noform', digits=3, unit='µm/N')} "
            "without). Why the ratio without the form is a tenth above 2 is not decomposed here.")


# --- the rows ------------------------------------------------------------------------------------


def rows() -> list[Row]:
    out: list[Row] = []
    add = out.append
    add(Row("PMAC-only: max predicted deflection (filtered force / k_n)", "9.23 µm", "", cmd("lin_pmaconly"),
            ("lin_pmaconly",), lambda R: {"p": _s(R["lin_pmaconly"], "max_predicted_deflection_um")},
            lambda S: S.f("p", 2, "µm")))
    add(Row("PMAC-only: max measured deflection (groove)", "26.86 µm", "", "(same run)", ("lin_pmaconly",),
            lambda R: {"m": _s(R["lin_pmaconly"], "max_measured_deflection_um")}, lambda S: S.f("m", 2, "µm")))
    add(Row("multiplication factor", "2.90", "2.3–3.5", "(same run)", ("lin_pmaconly",),
            lambda R: {"mf": _s(R["lin_pmaconly"], "multiplication_factor")}, lambda S: S.f("mf", 2),
            lambda q: 2.3 <= q["mf"] <= 3.5))
    add(Row("… the same tool made isotropic (k_r = k_a, same normal stiffness): no feed-force lift", "—",
            "below the factor (the coupling's share)", cmd("lin_pmaconly_iso"), ("lin_pmaconly", "lin_pmaconly_iso"),
            lambda R: {"mf": _s(R["lin_pmaconly_iso"], "multiplication_factor"),
                       "full": _s(R["lin_pmaconly"], "multiplication_factor")},
            lambda S: S.f("mf", 2), lambda q: q["mf"] < q["full"]))
    add(Row("… the shank leaning against the feed (`tool.tilt_azimuth_deg=180`; not stated in the thesis)", "—",
            "", cmd("lin_pmaconly_back"), ("lin_pmaconly_back",),
            lambda R: {"mf": _s(R["lin_pmaconly_back"], "multiplication_factor")}, lambda S: S.f("mf", 2)))
    add(Row("peak-to-mean of the machine's own F_z trace (deepest tenth)", "— (the factor's premise, §5.2.1)",
            "≈ factor, within 10 %", cmd("lin_pmaconly"), ("lin_pmaconly",),
            lambda R: {"ptm": _ptm(R, "lin_pmaconly"),
                       "mf": _s(R["lin_pmaconly"], "multiplication_factor")},
            lambda S: S.f("ptm", 2), lambda q: abs(q["mf"] / q["ptm"] - 1) <= 0.10, _why_ptm))
    add(Row("… without the surface form (`workpiece.form_pv_um=0`): factor and peak-to-mean", "—", "",
            cmd("lin_pmaconly_noform"), ("lin_pmaconly_noform",),
            lambda R: {"mf": _s(R["lin_pmaconly_noform"], "multiplication_factor"),
                       "ptm": _ptm(R, "lin_pmaconly_noform")},
            lambda S: f"factor {S.f('mf', 2)}, peak-to-mean {S.f('ptm', 2)}"))
    add(Row("uncompensated linear groove: max error", "~25–27 µm", "20–35 µm", cmd("lin_none"), ("lin_none",),
            lambda R: {"e": _err(R, "lin_none")}, lambda S: S.f("e", 1, "µm"), lambda q: 20 <= q["e"] <= 35,
            _why_uncomp))
    add(Row("predicted-deflection compensation: max error", "a few µm (Fig. 28)", "≥ 80 % less", cmd("lin_defl"),
            ("lin_none", "lin_defl"),
            lambda R: {"e": _err(R, "lin_defl"), "red": 100 * (1 - _err(R, "lin_defl") / _err(R, "lin_none"))},
            lambda S: f"{S.f('e', 1, 'µm')}, {S.f('red', 0, '% less')}", lambda q: q["red"] >= 80, _why_defl))
    add(Row("… both without the surface form (`workpiece.form_pv_um=0`)", "—", "", cmd("lin_defl_noform"),
            ("lin_none_noform", "lin_defl_noform"),
            lambda R: {"e0": _err(R, "lin_none_noform"), "e": _err(R, "lin_defl_noform"),
                       "red": _red(R, "lin_defl_noform", "lin_none_noform")},
            lambda S: f"{S.f('e0', 1)} → {S.f('e', 1, 'µm')}, {S.f('red', 0, '% less')}"))
    add(Row("deflection compensation with a 0.4 s force drop-out", "stable (encoder stays in the loop)",
            "no fault, error below uncompensated", cmd("lin_defl_dropout"), ("lin_none", "lin_defl_dropout"),
            lambda R: {"e": _err(R, "lin_defl_dropout"), "e0": _err(R, "lin_none"),
                       "faults": float(len(R["lin_defl_dropout"]["summary"]["faults"]))},
            lambda S: f"max error {S.f('e', 1, 'µm')}, faults {S.f('faults', 0)}",
            lambda q: q["faults"] == 0 and q["e"] < q["e0"]))
    add(Row("predicted-depth compensation, thesis settings (eq. 7 filter in the loop)", "only ~1 of 35 runs acceptable",
            "not acceptable (worse than none)", cmd("lin_depth"), ("lin_none", "lin_depth"),
            lambda R: {"e": _err(R, "lin_depth"), "e0": _err(R, "lin_none"), "back": _e(R["lin_depth"], "back_um")},
            lambda S: f"max error {S.f('e', 1, 'µm')} (uncompensated {S.f('e0', 1)}); backs away "
                      f"{S.f('back', 2, 'µm')} at the start", lambda q: q["e"] > q["e0"]))
    add(Row("predicted-depth compensation, a run that survives (no PMAC filter)", "14 → 8 µm (43 % less)",
            "20–70 % less", cmd("lin_depth_nofilter"), ("lin_none", "lin_depth_nofilter"),
            lambda R: {"e0": _err(R, "lin_none"), "e": _err(R, "lin_depth_nofilter"),
                       "red": 100 * (1 - _err(R, "lin_depth_nofilter") / _err(R, "lin_none")),
                       "back": _e(R["lin_depth_nofilter"], "back_um")},
            lambda S: f"{S.f('e0', 1)} → {S.f('e', 1, 'µm')}, {S.f('red', 0, '% less')}; backs away "
                      f"{S.f('back', 2, 'µm')}", lambda q: 20 <= q["red"] <= 70, _why_depth_nofilter))
    add(Row("predicted depth with a 0.4 s force drop-out at 8 s", "predicted depth → 0, the loop plunges",
            "plunge > 5 µm", cmd("lin_depth_nofilter_dropout"), ("lin_depth_nofilter_dropout",),
            lambda R: {"pl": _e(R["lin_depth_nofilter_dropout"], "plunge_um"),
                       "faults": float(len(R["lin_depth_nofilter_dropout"]["summary"]["faults"]))},
            lambda S: f"plunges {S.f('pl', 1, 'µm')} below the desired depth; {S.f('faults', 0)} fault frames",
            lambda q: q["pl"] > 5))
    touch = tuple(f"touch_depth_{n:g}" for n in TOUCH_N)

    def touch_q(R: Mapping[str, Mapping[str, Any]]) -> Quantities:
        b = [_e(R[n], "back_um") for n in touch]
        return {**{f"b{i}": v for i, v in enumerate(b)},
                "grows": float(all(b1 >= b0 for b0, b1 in itertools.pairwise(b)) and b[-1] > 1.0)}

    add(Row("predicted-depth start transient: touch off, then the groove from the contact",
            "zero desired depth but a measured force: the loop backs away (significant start error)",
            "backing away grows with the contact, > 1 µm at 2 N", RUNS[touch[2]].command(), touch, touch_q,
            lambda S: "backs away " + ", ".join(f"{S.f(f'b{i}', 2, 'µm')} at {n:g} N" for i, n in enumerate(TOUCH_N)),
            lambda q: q["grows"] > 0.5))
    for n, label, judged in (("lin_depthpmac", "thesis settings: α = 0.99, ×2.90", True),
                             ("lin_depthpmac_fast", "faster PMAC filter α = 0.9 (τ = 12 ms; not the thesis's)", False)):
        add(Row(f"predicted depth on the PMAC alone (§5.2.1: filtered F_z × factor → Fig. 2), {label}",
                "14 → 8 µm (43 % less); ~1 of 35 runs acceptable", "20–70 % less" if judged else "", cmd(n),
                ("lin_none", n),
                _bound(lambda R, n: {"e0": _err(R, "lin_none"), "e": _err(R, n), "red": 100 * (1 - _err(R, n) / _err(R, "lin_none")),
                                     "faults": float(len(R[n]["summary"]["faults"]))}, n),
                lambda S: f"{S.f('e0', 1)} → {S.f('e', 1, 'µm')}, {S.f('red', 0, '% less')}; "
                          f"{S.f('faults', 0)} fault frames",
                (lambda q: 20 <= q["red"] <= 70) if judged else None, _why_depthpmac if judged else None))
    add(Row("… start transient: touch off (thesis: 0.1 N), then the groove (α = 0.99)",
            "zero desired depth but a measured force: backs away", "grows with the contact, > 0.5 µm at 1 N",
            cmd("touch_depthpmac_1"), ("touch_depthpmac_0.1", "touch_depthpmac_1"),
            lambda R: {"b0": _e(R["touch_depthpmac_0.1"], "back_um"), "b1": _e(R["touch_depthpmac_1"], "back_um")},
            lambda S: f"backs away {S.f('b0', 2, 'µm')} at 0.1 N, {S.f('b1', 2, 'µm')} at 1 N of start contact",
            lambda q: q["b1"] >= q["b0"] and q["b1"] > 0.5, _why_touch_pmac))
    add(Row("… the same with the faster PMAC filter (α = 0.9; not the thesis's)", "—", "",
            cmd("touch_depthpmac_fast_1"), ("touch_depthpmac_fast_1",),
            lambda R: {"b": _e(R["touch_depthpmac_fast_1"], "back_um")},
            lambda S: f"backs away {S.f('b', 2, 'µm')} at 1 N of start contact"))
    add(Row("… force drop-out at 8 s (α = 0.9)", "predicted depth → 0, the loop plunges", "plunge > 5 µm",
            cmd("lin_depthpmac_fast_dropout"), ("lin_depthpmac_fast_dropout",),
            lambda R: {"pl": _e(R["lin_depthpmac_fast_dropout"], "plunge_um")},
            lambda S: f"plunges {S.f('pl', 1, 'µm')} below the desired depth", lambda q: q["pl"] > 5))
    for k, label in (("sine1", "one-period sine"), ("sine2", "two-period sine")):
        add(Row(f"{label}: compensated max error (uncompensated)", "larger than the slot", "larger than slot",
                cmd(f"{k}_defl"), (f"{k}_defl", f"{k}_none", "lin_defl"),
                _bound(lambda R, k: {"e": _err(R, f"{k}_defl"), "u": _err(R, f"{k}_none"), "l": _err(R, "lin_defl")}, k),
                lambda S: f"{S.f('e', 1, 'µm')} ({S.f('u', 1, 'µm')}); slot {S.f('l', 1, 'µm')}",
                lambda q: q["e"] > q["l"], _why_sine1 if k == "sine1" else None))
        add(Row(f"{label}: without the first-order filters (§5.6.3)", "smaller error", "", cmd(f"{k}_defl_nofilter"),
                (f"{k}_defl", f"{k}_defl_nofilter"),
                _bound(lambda R, k: {"e": _err(R, f"{k}_defl_nofilter"),
                                     "share": 100 * (1 - _err(R, f"{k}_defl_nofilter") / _err(R, f"{k}_defl"))}, k),
                lambda S: f"{S.f('e', 1, 'µm')}: filter-lag share {S.f('share', 0, '%')}"))
        add(Row(f"{label}: without the surface form (§5.5.2, Fig. 40)", "—", "", cmd(f"{k}_defl_noform"),
                (f"{k}_defl", f"{k}_defl_noform"),
                _bound(lambda R, k: {"e": _err(R, f"{k}_defl_noform"),
                                     "share": 100 * (1 - _err(R, f"{k}_defl_noform") / _err(R, f"{k}_defl"))}, k),
                lambda S: f"{S.f('e', 1, 'µm')}: surface share {S.f('share', 0, '%')}"))
    for n, label, fig in (("air_lin", "linear", "Fig. 50"), ("air_sine2", "two-period sine", "Fig. 51")):
        add(Row(f"z-axis transients, {label} profile, non-cutting (§5.6.2)", f"{fig} (its scale is lost)", "",
                cmd(n), (n,), _bound(lambda R, n: {"mx": _e(R[n], "z_ferr_max_um"), "rms": _e(R[n], "z_ferr_rms_um")}, n),
                lambda S: f"z following error max {S.f('mx', 2, 'µm')}, rms {S.f('rms', 2, 'µm')}"))
    for groove, k in (("linear", "lin"), ("one-period sine", "sine1"), ("two-period sine", "sine2")):
        add(Row(f"repeatability (§5.4): tool 1 vs tool 2, {groove}, deflection compensation",
                "tool 1's errors below tool 2's (Figs. 35–37)", "tool 1 below tool 2", cmd(f"{k}_defl_tool2"),
                (f"{k}_defl", f"{k}_defl_tool2"),
                _bound(lambda R, k: {"a": _err(R, f"{k}_defl"), "b": _err(R, f"{k}_defl_tool2")}, k),
                lambda S: f"max error {S.f('a', 1)} (tool 1) vs {S.f('b', 1, 'µm')} (tool 2)",
                lambda q: q["a"] < q["b"]))
    for run, base, table in (("lin_none_heavy", "lin_none", "4"), ("lin_defl_heavy", "lin_defl", "5")):
        add(Row(f"Table {table}: integral term and servo voltage vs profile, and with a z slide the cutting "
                "force cannot move (100× mass)", "−0.29 / +0.05" if table == "4" else "−0.30 / +0.02",
                "|r| falls (the cause)", cmd(run), (base, run),
                _bound(lambda R, run, base: {
                    "i": R[base]["extra"]["correlation"]["i_error"], "v": R[base]["extra"]["correlation"]["servo_voltage"],
                    "ih": R[run]["extra"]["correlation"]["i_error"], "vh": R[run]["extra"]["correlation"]["servo_voltage"]}, run, base),
                lambda S: f"r_I {S.f('i', 2)}, r_V {S.f('v', 2)} → heavy slide r_I {S.f('ih', 2)}, r_V {S.f('vh', 2)}",
                lambda q: abs(q["ih"]) < abs(q["i"]) and abs(q["vh"]) < abs(q["v"])))
    add(Row("old vs improved maximum capture (compensated)", "improved: better profile (Fig. 47)",
            "improved smaller", cmd("lin_defl_improved"), ("lin_defl", "lin_defl_improved"),
            lambda R: {"a": _err(R, "lin_defl"), "b": _err(R, "lin_defl_improved"),
                       "ra": _s(R["lin_defl"], "rms_error_um"), "rb": _s(R["lin_defl_improved"], "rms_error_um")},
            lambda S: f"max {S.f('a', 1)} → {S.f('b', 1, 'µm')}, rms {S.f('ra', 2)} → {S.f('rb', 2, 'µm')}",
            lambda q: q["b"] < q["a"], _why_capture))
    add(Row("… with equal flutes (no runout): the capture's reading and the groove come from the same pass",
            "—", "improved smaller", cmd("lin_defl_improved_norunout"),
            ("lin_defl_norunout", "lin_defl_improved_norunout"),
            lambda R: {"a": _err(R, "lin_defl_norunout"), "b": _err(R, "lin_defl_improved_norunout")},
            lambda S: f"max {S.f('a', 1)} → {S.f('b', 1, 'µm')}", lambda q: q["b"] < q["a"]))
    add(Row("halving the tool stiffness: groove deflection per newton of captured force (regression along x)",
            "δ = F/k", "×2 ± 10 %", cmd("lin_none_soft"), ("lin_none", "lin_none_soft"),
            lambda R: {"a": _e(R["lin_none"], "deflection_per_captured_n_um"),
                       "b": _e(R["lin_none_soft"], "deflection_per_captured_n_um"),
                       "r": _e(R["lin_none_soft"], "deflection_per_captured_n_um")
                       / _e(R["lin_none"], "deflection_per_captured_n_um"),
                       "d0": _s(R["lin_none"], "max_measured_deflection_um"),
                       "d1": _s(R["lin_none_soft"], "max_measured_deflection_um")},
            lambda S: f"{S.f('a', 2)} → {S.f('b', 2, 'µm/N')} (×{S.f('r', 2)}); max deflection "
                      f"{S.f('d0', 1)} → {S.f('d1', 1, 'µm')}", lambda q: abs(q["r"] - 2) <= 0.2, _why_soft))
    add(Row("… both without the surface form (`workpiece.form_pv_um=0`)", "—", "", cmd("lin_none_soft_noform"),
            ("lin_none_noform", "lin_none_soft_noform"),
            lambda R: {"a": _e(R["lin_none_noform"], "deflection_per_captured_n_um"),
                       "b": _e(R["lin_none_soft_noform"], "deflection_per_captured_n_um"),
                       "r": _per_n(R, "lin_none_soft_noform", "lin_none_noform")},
            lambda S: f"{S.f('a', 3)} → {S.f('b', 3, 'µm/N')} (×{S.f('r', 2)})"))

    def spin_q(R: Mapping[str, Mapping[str, Any]]) -> Quantities:
        a, b = R["lin_none_10krpm_short"]["extra"], R["lin_none_20krpm"]["extra"]
        return {"fa": a["force_line_hz"], "fb": b["force_line_hz"], "na": float(a["flutes_cutting"]),
                "nb": float(b["flutes_cutting"]), "f1b": b["flute_force_n"][1] if len(b["flute_force_n"]) > 1 else 0.0}

    add(Row("doubling the spindle speed: strongest line of F_z, and the flutes that cut (pass log)",
            "333 Hz at 10,000 rpm (2 flutes)", "line = cutting flutes × rpm/60 at both speeds", cmd("lin_none_20krpm"),
            ("lin_none_10krpm_short", "lin_none_20krpm"), spin_q,
            lambda S: f"{S.f('fa', 0)} Hz, {S.f('na', 0)} flutes → {S.f('fb', 0)} Hz, {S.f('nb', 0)} flute(s) "
                      f"(flute 1: {S.f('f1b', 2, 'N')})",
            lambda q: abs(q["fa"] - q["na"] * 10_000 / 60) < 2.0 and abs(q["fb"] - q["nb"] * 20_000 / 60) < 2.0))
    add(Row("doubling the spindle speed: feed per tooth (x between tooth passes, pass log)", "5 µm",
            "½ (±2 %), 5 µm at 10,000 rpm", "(same runs)", ("lin_none_10krpm_short", "lin_none_20krpm"),
            lambda R: {"a": _e(R["lin_none_10krpm_short"], "feed_per_tooth_um"),
                       "b": _e(R["lin_none_20krpm"], "feed_per_tooth_um"),
                       "fa": _e(R["lin_none_10krpm_short"], "mean_fz_n"), "fb": _e(R["lin_none_20krpm"], "mean_fz_n")},
            lambda S: f"{S.f('a', 2)} → {S.f('b', 2, 'µm')}; mean F_z {S.f('fa', 2)} → {S.f('fb', 2, 'N')}",
            lambda q: abs(q["b"] / q["a"] - 0.5) <= 0.01 and abs(q["a"] - 5.0) <= 0.1))
    return out


# --- plots ---------------------------------------------------------------------------------------


def plots(results: Results, out: Path, img: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img.mkdir(parents=True, exist_ok=True)
    seed = min(results)
    R = results[seed]
    folder = out / f"s{seed}"

    def load(n: str) -> Any:
        return np.load(folder / f"{n}.npz")

    for group, names, title in (
        ("linear", ["lin_none", "lin_defl", "lin_depth_nofilter"], "Linear slotting cut (Fig. 24–28 style)"),
        ("sine1", ["sine1_none", "sine1_defl", "sine1_defl_nofilter"], "One-period modified sine (Fig. 29–31)"),
        ("sine2", ["sine2_none", "sine2_defl", "sine2_defl_nofilter"], "Two-period modified sine (Fig. 32–34)"),
        ("capture", ["lin_defl", "lin_defl_improved"], "Old vs improved maximum capture (Fig. 47)"),
        ("dropout", ["lin_defl_dropout", "lin_depth_nofilter_dropout"], "Force drop-out at 8.0–8.4 s"),
        ("depth", ["lin_none", "lin_depth", "lin_depth_nofilter"], "Predicted-depth compensation (Fig. 24–25)"),
    ):
        names = [n for n in names if n in R]
        if not names:
            continue
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.5, 6.0), sharex=True)
        first = load(names[0])
        a1.plot(first["x_mm"], -first["desired"], "k--", lw=1.2, label="desired")
        for n in names:
            z = load(n)
            lab = f"{R[n]['compensation']}" + (" (no first-order filter)" if "nofilter" in n else "") + (
                " (improved capture)" if "improved" in n else "") + (" (drop-out)" if "dropout" in n else "")
            a1.plot(z["x_mm"], -z["measured"], lw=1.0, label=lab)
            a2.plot(z["x_mm"], z["error"], lw=1.0, label=f"{lab}: max |e| {np.max(np.abs(z['error'])):.1f} µm")
        a1.set_ylabel("surface height [µm]")
        a1.set_title(f"{title}, seed {seed}")
        a1.legend(fontsize=8, loc="lower left")
        a1.grid(alpha=0.3)
        a2.axhline(0, color="k", lw=0.6)
        a2.set_xlabel("x along the groove [mm]")
        a2.set_ylabel("error: desired − measured depth [µm]")
        a2.legend(fontsize=8)
        a2.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(img / f"validation_{group}.png", dpi=110)
        plt.close(fig)
    air = [n for n in ("air_lin", "air_sine2") if n in R]
    if air:
        # the retract after the groove moves the axis fast (tens of µm of following error): the
        # right panel is scaled to the groove, where the table's rows measure
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.4))
        zmax = max(float(R[n]["extra"]["z_ferr_max_um"]) for n in air)
        for n in air:
            z = load(n)
            for ax in (a1, a2):
                ax.plot(z["t_pmac"], z["z_ferr_um"], lw=0.8, label=f"{RUNS[n].experiment}, non-cutting")
        a1.set_title(f"z-axis transients without cutting (Fig. 50–51 style), seed {seed}", fontsize=9)
        a2.set_ylim(-1.5 * zmax, 1.5 * zmax)
        a2.set_title(f"the same, scaled to the groove (max |error| there {zmax:.2f} µm)", fontsize=9)
        for ax in (a1, a2):
            ax.set_xlabel("time [s]")
            ax.set_ylabel("z following error [µm]")
            ax.grid(alpha=0.3)
        a1.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(img / "validation_ztransient.png", dpi=110)
        plt.close(fig)
    rates = [hz for hz in SAMPLE_RATES if all(f"rate_defl_{hz}" in results[s] for s in results)]
    if rates:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.4))
        for s in sorted(results):
            x = [results[s][f"rate_defl_{hz}"]["extra"] for hz in rates]
            a1.semilogx(rates, [100 * e["daq_captured_n"] / e["true_peak_n"] for e in x], "o-", color="C0", alpha=0.4)
            a2.semilogx(rates, [_err(results[s], f"rate_defl_{hz}") for hz in rates], "o-", color="C3", alpha=0.4)
        a1.axhline(100, color="k", lw=0.6)
        a1.set_xlabel("DAQ sample rate [Hz]")
        a1.set_ylabel("captured / true peak force [%]")
        a1.grid(alpha=0.3, which="both")
        a2.set_xlabel("DAQ sample rate [Hz]")
        a2.set_ylabel("max |profile error| [µm]")
        a2.set_title(f"deflection compensation, {len(results)} seeds")
        a2.grid(alpha=0.3, which="both")
        fig.tight_layout()
        fig.savefig(img / "validation_sampling.png", dpi=110)
        plt.close(fig)
    if "lin_pmaconly" in R:
        z = load("lin_pmaconly")
        fig, ax = plt.subplots(figsize=(7.5, 3.2))
        t0 = float(z["t_pmac"][-1]) - 1.5
        sel = (z["t_true"] > t0) & (z["t_true"] < t0 + 0.03)
        ax.plot(z["t_true"][sel], z["f_true"][sel], lw=0.8, label="true F_z (machine)")
        sel2 = (z["t_daq"] > t0) & (z["t_daq"] < t0 + 0.03)
        ax.plot(z["t_daq"][sel2], z["daq_captured"][sel2], lw=1.2, label="DAQ captured maximum")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("F_z [N]")
        ax.set_title(f"Tooth-pass waveform at the end of the slot (Fig. 12/21 style), seed {seed}")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(img / "validation_force.png", dpi=110)
        plt.close(fig)


# --- the document --------------------------------------------------------------------------------


def _mark(ok: bool | None) -> str:
    return "" if ok is None else ("✅" if ok else "❌")


def _bound(fn: Callable[..., Quantities], *names: Any) -> Callable[[Mapping[str, Mapping[str, Any]]], Quantities]:
    """``fn(R, *names)`` as a measure of one seed's runs ``R``, its run names bound now (a lambda
    in a loop would see the loop's last ones)."""
    return lambda R: fn(R, *names)


def _across(results: Results, fn: Callable[[Mapping[str, Mapping[str, Any]]], Quantities],
            needs: Sequence[str]) -> Spread | None:
    per = [fn(results[s]) for s in sorted(results) if all(n in results[s] for n in needs)]
    return Spread(per) if per else None


def document(results: Results, write_cmd: str) -> str:
    seeds = sorted(results)
    n_seeds = len(seeds)
    quorum = math.ceil(SEED_QUORUM * n_seeds)
    lines = [
        "# Validation against the thesis",
        "",
        f"Every emulator value below was measured by `{write_cmd}`: each row at seeds "
        f"{seeds[0]}–{seeds[-1]} ({n_seeds} seeds), shown as the mean and, in brackets, the range over the seeds. "
        "Each run is the same code path as `hilbridge run … --transport direct --seed S` (every transport gives the "
        "same logs bit for bit); the command beside a "
        "row reruns it at one seed. A target is met (✅) when the mean meets it **and** at least "
        f"{quorum} of the {n_seeds} seeds do; the columns say which. Nothing below is written into the code: the "
        "multiplication factor, the errors and the sampling losses come out of the simulated force waveform, the "
        "tool's deflection, the devices' sampling and the loop dynamics; every number in the prose is "
        "taken from the same runs. The seed changes the workpiece's surface form (Fig. 40), the load-cell "
        "noise and drift and the profilometer's mounting tilt.",
        "",
        "| quantity | thesis | emulator: mean (range) | target | on the mean | seeds meeting | command |",
        "|---|---|---|---|---|---|---|",
    ]
    verdicts: dict[str, Verdict] = {}
    for row in rows():
        v = evaluate(row, results)
        if v is None:
            continue
        verdicts[row.quantity] = v
        seeds_col = "" if v.on_mean is None else f"{v.seeds_ok}/{v.spread.n} {_mark(v.seeds_ok >= quorum)}"
        lines.append(f"| {row.quantity} | {row.thesis} | {row.show(v.spread)} | {row.target or '—'} | "
                     f"{_mark(v.on_mean)} | {seeds_col} | `{row.command}` |")
    failed = [q for q, v in verdicts.items() if v.met is False]
    lines += ["", f"Targets met on the mean and on ≥ {quorum}/{n_seeds} seeds: "
              f"{sum(1 for v in verdicts.values() if v.met)} of {sum(1 for v in verdicts.values() if v.met is not None)}."
              + (" The others are below, each with what keeps it from being met." if failed else ""), ""]
    lines += not_met(results, verdicts)
    lines += ["![linear](img/validation_linear.png)", "", "![force](img/validation_force.png)", ""]
    lines += reading(results)
    lines += sampling_table(results)
    for group, title in (("sine1", "One-period modified sine"), ("sine2", "Two-period modified sine"),
                         ("ztransient", "z-axis transients without cutting"),
                         ("capture", "Old vs improved maximum capture"), ("dropout", "Force drop-out"),
                         ("depth", "Predicted-depth compensation")):
        lines += [f"## {title}", "", f"![{group}](img/validation_{group}.png)", ""]
    lines += correlation_tables(results)
    lines += run_summaries(results)
    lines += ["## Calibration choices", "",
              "See [calibration.md](calibration.md), [machine-model.md](machine-model.md), [daq.md](daq.md) "
              "and [pmac.md](pmac.md).", ""]
    return "\n".join(lines)


def not_met(results: Results, verdicts: Mapping[str, Verdict]) -> list[str]:
    """One point per target not met: on the mean or not, how many seeds meet it, and why (from the runs)."""
    by_name = {r.quantity: r for r in rows()}
    out = []
    for q, v in verdicts.items():
        if v.met is not False:
            continue
        why = by_name[q].why_not
        try:
            reason = why(results) if why is not None else "not diagnosed."
        except KeyError:  # a run the reason needs was left out (--only)
            reason = "its diagnosis needs runs left out of this regeneration."
        out.append(f"* *{q}* — {'met' if v.on_mean else 'missed'} on the mean, {v.seeds_ok} of {v.spread.n} "
                   f"seeds meet it: {reason}")
    return ["## Targets not met, and why", "", *out, ""] if out else []


def sampling_table(results: Results) -> list[str]:
    rates = [hz for hz in SAMPLE_RATES if all(f"rate_defl_{hz}" in results[s] for s in results)]
    if not rates:
        return []
    lines = ["## The sampling limit that motivated the DAQ", "",
             "Maximum capture of F_z against the true per-revolution peak (deepest tenth of the slot),",
             "and the compensation error that follows, for DAQ rates from the PMAC's 752 Hz to 10 kHz.",
             "The first row is what a maximum-hold over the PMAC's own 752 Hz samples reads; the DAQ",
             "rows use the improved capture (maximum over one revolution) so that only the sampling",
             "differs. Below ~2 kHz the Butterworth cut-off is clamped to 0.45 × the sample rate.", "",
             "| sampling | samples / rev | captured / true peak | max error (deflection comp.) | command |",
             "|---|---|---|---|---|"]
    sp = _across(results, lambda R: {"c": 100 * _e(R["lin_pmaconly"], "pmac_hold_n") / _e(R["lin_pmaconly"],
                                                                                           "true_peak_n")},
                 ("lin_pmaconly",))
    if sp is not None:
        lines.append(f"| PMAC 752 Hz max-hold | 4.5 | {sp.f('c', 1, '%')} | — | `{cmd('lin_pmaconly')}` |")
    for hz in rates:
        n = f"rate_defl_{hz}"
        sp = _across(results, _bound(lambda R, n: {"c": 100 * _e(R[n], "daq_captured_n") / _e(R[n], "true_peak_n"),
                                                     "e": _err(R, n)}, n), (n,))
        assert sp is not None
        lines.append(f"| DAQ {hz} Hz | {hz * 60 / 10000:.1f} | {sp.f('c', 1, '%')} | {sp.f('e', 1, 'µm')} | "
                     f"`{cmd(n)}` |")
    return [*lines, "", "![sampling](img/validation_sampling.png)", ""]


THESIS_T45 = {"unfiltered_force": (-0.4808, -0.4623), "filtered_force": (-0.5134, -0.4936),
              "captured_max_force": (-0.8634, -0.8569), "pmac_filtered_deflection": (-0.9693, -0.9707),
              "z_encoder": (-0.9989, -0.9989), "p_error": (0.1881, 0.183), "i_error": (-0.2892, -0.3003),
              "d_error": (0.0612, 0.0415), "servo_voltage": (0.0499, 0.0235),
              "surface_before": (-0.2097, -0.2299)}


def correlation_tables(results: Results) -> list[str]:
    def corr(run: str) -> Callable[[Mapping[str, Mapping[str, Any]]], Quantities]:
        return lambda R: {k: float(R[run]["extra"]["correlation"].get(k, float("nan"))) for k in THESIS_T45}

    c4 = _across(results, corr("lin_none"), ("lin_none",))
    c5 = _across(results, corr("lin_defl"), ("lin_defl",))
    if c4 is None or c5 is None:
        return []
    lines = ["## Cross-correlation with the measured profile (Tables 4 and 5)", "",
             "Pearson's r along x against the measured profile height, mean (range) over the seeds.", "",
             "| variable | thesis T4 (uncomp.) | emulator | thesis T5 (comp.) | emulator |", "|---|---|---|---|---|"]
    for k, (t4, t5) in THESIS_T45.items():
        lines.append(f"| {k} | {t4} | {c4.f(k, 3)} | {t5} | {c5.f(k, 3)} |")
    return [*lines, ""]


def run_summaries(results: Results) -> list[str]:
    lines = ["## Run summaries", "", "Mean (range) over the seeds.", "",
             "| run | max error µm | rms µm | pred. δ µm | meas. δ µm | wall s (mean) |", "|---|---|---|---|---|---|"]
    names = sorted({n for s in results for n in results[s]})
    for n in names:
        sp = _across(results, _bound(lambda R, n: {"e": _err(R, n), "r": _s(R[n], "rms_error_um"),
                                                     "p": _s(R[n], "max_predicted_deflection_um"),
                                                     "m": _s(R[n], "max_measured_deflection_um"),
                                                     "w": _s(R[n], "wall_time_s")}, n), (n,))
        assert sp is not None
        lines.append(f"| {n} | {sp.f('e', 2)} | {sp.f('r', 2)} | {sp.f('p', 2)} | {sp.f('m', 2)} | "
                     f"{sp.mean['w']:.1f} |")
    return [*lines, ""]


def _m(results: Results, fn: Callable[[Mapping[str, Mapping[str, Any]]], float], *needs: str) -> float:
    """Mean over the seeds that have ``needs`` of one number (NaN if none has)."""
    vals = [fn(results[s]) for s in results if all(n in results[s] for n in needs)]
    return float(np.mean(vals)) if vals else float("nan")


def _more(a: float, b: float, more: str, less: str) -> str:
    return more if a > b else less


def reading(results: Results) -> list[str]:
    """The prose under the table: every number is a mean over the seeds of these runs."""
    from firmware_sim.base import Params
    from firmware_sim.cutting import (
        TABLE1_MEASURED_N_PER_M,
        TOOL2_NORMAL_N_PER_M,
        flute_radial_offsets_um,
        normal_stiffness_n_per_m,
    )
    from firmware_sim.machine import Machine

    mp = Params(Machine.PARAMS)

    def m(fn: Callable[[Mapping[str, Mapping[str, Any]]], float], *needs: str) -> float:
        return _m(results, fn, *needs)

    def ex(run: str, key: str, i: int | None = None) -> float:
        return m(lambda R: float(R[run]["extra"][key] if i is None else R[run]["extra"][key][i]), run)

    def err(run: str) -> float:
        return m(lambda R: _err(R, run), run)

    out = ["## Reading the rows", ""]
    k_n = normal_stiffness_n_per_m(1_421_000.0, 98_930.0, 25.0)
    if {"lin_none", "lin_pmaconly", "lin_pmaconly_iso"} <= set(results[min(results)]):
        f = [ex("lin_none", "flute_force_n", j) for j in (0, 1)]
        dfl = [ex("lin_none", "flute_deflection_um", j) for j in (0, 1)]
        bot = [ex("lin_none", "flute_bottom_um", j) for j in (0, 1)]
        low = int(np.argmin(bot))
        mf = m(lambda R: _s(R["lin_pmaconly"], "multiplication_factor"), "lin_pmaconly")
        mf_iso = m(lambda R: _s(R["lin_pmaconly_iso"], "multiplication_factor"), "lin_pmaconly_iso")
        lift = ex("lin_none", "feed_force_lift")
        mf_lo = min(_s(results[s]["lin_pmaconly"], "multiplication_factor") for s in results if "lin_pmaconly" in results[s])
        mf_hi = max(_s(results[s]["lin_pmaconly"], "multiplication_factor") for s in results if "lin_pmaconly" in results[s])
        out += [
            "* **The multiplication factor comes from the groove's envelope and the feed force.** The surface is "
            "the envelope of every flute pass (no rule picks one). Over the deepest tenth of the slot the two "
            f"flutes carry {f[0]:.2f} and {f[1]:.2f} N at the slot bottom and deflect {dfl[0]:.1f} and "
            f"{dfl[1]:.1f} µm; with their runout reach their tips sit {bot[0]:.1f} and {bot[1]:.1f} µm above the "
            f"slide, so flute {low} — the one with the {_more(f[low], f[1 - low], 'larger', 'smaller')} force — "
            "leaves the bottom, while the DAQ captures, and the factor scales the PMAC's filtered mean to, the "
            "larger peak. The tool's cross-compliance lifts the tip under the slot wall's push along the feed by "
            f"{100 * lift:.0f} % beyond F_z/k (machine-model.md). An isotropic tool of the same normal stiffness "
            f"(no lift) gives a factor of {mf_iso:.2f}; the Table 1 tool gives {mf:.2f} (thesis 2.90). The factor "
            "rests on two things the thesis does not state: the lean of the shank (along the feed here; against "
            "it the row above shows the factor collapse, the lift turning into a push down) and the runout "
            f"phase. Its spread over the seeds ({mf_lo:.2f}–{mf_hi:.2f}) comes from the seeded surface form"
            + (f" (without it: {_over(results, lambda R: _s(R['lin_pmaconly_noform'], 'multiplication_factor'), 'lin_pmaconly_noform', digits=2)})."
               if "lin_pmaconly_noform" in results[min(results)] else "."),
        ]
        e0 = err("lin_none")
        pred = m(lambda R: _s(R["lin_pmaconly"], "max_predicted_deflection_um"), "lin_pmaconly")
        meas = m(lambda R: _s(R["lin_pmaconly"], "max_measured_deflection_um"), "lin_pmaconly")
        out += [
            f"* **The uncompensated error ({e0:.1f} µm against the thesis's ~25–27 µm)** is the deflection left in "
            f"the groove ({meas:.1f} µm against 26.86 µm). The PMAC's filtered force at the deepest point, "
            f"{pred:.2f} µm × k_n = {pred * k_n * 1e-6:.2f} N, is {100 * (1 - pred / 9.23):.0f} % below the thesis's "
            f"(9.23 µm × k_n = {9.23 * k_n * 1e-6:.2f} N): the emulated cut pushes {_more(pred, 9.23, 'harder', 'less hard')} "
            "at the end of the ramp than the thesis's, and the deflection scales with the force. The force "
            "magnitude is Fig. 2's, at the depth the deflected tool really cuts; nothing was scaled to close the gap.",
        ]
    if {"lin_none", "lin_depth_nofilter", "lin_depthpmac", "lin_depthpmac_fast"} <= set(results[min(results)]):
        e0 = err("lin_none")
        e_d, e_p, e_pf = err("lin_depth_nofilter"), err("lin_depthpmac"), err("lin_depthpmac_fast")
        out += [
            "* **Predicted depth.** With the DAQ's prediction and without the PMAC's filter the depth law takes "
            f"the error from {e0:.1f} to {e_d:.1f} µm ({100 * (1 - e_d / e0):.0f} % less; the thesis's one "
            "acceptable run of ~35: 43 %). On the PMAC alone (§5.2.1's experiment, the filtered F_z × 2.90 through "
            f"Fig. 2) the eq. 7 filter, τ = {_tau_s():.2f} s, sits inside the z position loop: the loop oscillates with a "
            f"growing amplitude and ends at {e_p:.1f} µm with following-error faults — not acceptable, as 34 of the "
            f"thesis's ~35 runs were; its 14 → 8 µm does not come out. A {_tau_s() / _tau_s(FAST_FILTER):.0f} times faster filter "
            f"(α = {FAST_FILTER['pmac.alpha']:g}) survives "
            f"at {e_pf:.1f} µm ({100 * (1 - e_pf / e0):.0f} % less). The plunge on a drop-out comes out on both "
            "chains as the thesis describes, the start transient (backing away at zero desired depth) on the DAQ "
            "chain only (see *Targets not met* for the PMAC chain).",
        ]
    need = {"sine1_defl", "sine2_defl", "lin_defl", "sine1_defl_nofilter", "sine2_defl_nofilter",
            "sine1_defl_noform", "sine2_defl_noform", "air_sine2"}
    if need <= set(results[min(results)]):
        tau_s = _tau_s()
        parts = []
        for k, w in _sine_w_rad_s().items():
            parts.append(f"{err(f'{k}_defl'):.1f} µm ({_lag_deg(tau_s, w):.0f}° of filter lag at "
                         f"{w:.2f} rad/s; {err(f'{k}_defl_nofilter'):.1f} µm without the filters, "
                         f"{err(f'{k}_defl_noform'):.1f} µm without the surface form)")
        out += [
            "* **Sine grooves.** Compensated, the one- and two-period grooves end at " + " and ".join(parts) +
            f", against {err('lin_defl'):.1f} µm for the slot. The z axis itself tracks the two-period profile "
            f"within {ex('air_sine2', 'z_ferr_max_um'):.2f} µm without cutting (§5.6.2's non-cutting run): the "
            "identified axis (Table 2's PID on the plant fitted to Table 3 and Fig. 11) has no transients of the "
            "size the thesis's Figs. 31/34 suggest (±20–40 µm axes), and neither friction nor amplifier limits "
            "can be identified from the surviving text (Figs. 50–51 are captions only). The thesis's larger "
            "sine errors are therefore not reproduced; what the emulator shows is each named source's share "
            "by a rerun without it.",
        ]
    if {"lin_defl", "lin_defl_improved", "lin_defl_norunout", "lin_defl_improved_norunout"} <= set(results[min(results)]):
        c_old = m(lambda R: _e(R["lin_defl"], "daq_captured_n") / _e(R["lin_defl"], "true_peak_n"), "lin_defl")
        c_new = m(lambda R: _e(R["lin_defl_improved"], "daq_captured_n") / _e(R["lin_defl_improved"], "true_peak_n"),
                  "lin_defl_improved")
        out += [
            f"* **Old vs improved capture.** The old capture (free-running 10 ms reset) reads {100 * c_old:.0f} % "
            f"of the true per-revolution peak, the improved one (maximum over one revolution) {100 * c_new:.0f} %. "
            f"Compensated errors: {err('lin_defl'):.1f} (old) and {err('lin_defl_improved'):.1f} µm (improved), the "
            f"largest {ex('lin_defl', 'x_max_error_mm'):.1f} and {ex('lin_defl_improved', 'x_max_error_mm'):.1f} mm "
            f"into the groove; at its end {ex('lin_defl', 'end_error_um'):+.1f} and "
            f"{ex('lin_defl_improved', 'end_error_um'):+.1f} µm (+ = material left). Under runout the groove is "
            "left by the flute with the smaller force while both captures chase the larger peak, and the feed "
            f"force's lift grows with the depth ({100 * ex('lin_defl', 'feed_force_lift'):.0f} % at the deep end of "
            "the compensated groove): the improved capture over-compensates the shallow part, the old one's "
            "low reading under-compensates the deep end, and the two errors trade places rather than shrink. "
            f"With equal flutes: {err('lin_defl_norunout'):.1f} (old) and {err('lin_defl_improved_norunout'):.1f} µm "
            "(improved).",
        ]
    if {"lin_none", "lin_none_heavy"} <= set(results[min(results)]):
        def c(run: str, key: str) -> float:
            return m(lambda R: float(R[run]["extra"]["correlation"][key]), run)
        f_mean = ex("lin_none", "true_mean_n")
        hold_v = f_mean / (mp.f("axis.z.mass_kg") * mp.f("axis.z.gain_m_per_s2_per_v"))
        out += [
            "* **Tables 4/5: integral term and servo voltage.** The z servo holds the slide against the mean "
            f"cutting force ({f_mean:.2f} N at the deepest tenth: {hold_v:.2f} V with the assumed "
            f"{mp.f('axis.z.mass_kg'):g} kg slide and the identified plant), and the "
            f"force grows with the depth, so the integral term and the servo voltage follow the profile "
            f"(r = {c('lin_none', 'i_error'):.2f} and {c('lin_none', 'servo_voltage'):.2f}). With a slide the cutting "
            f"force cannot move (100×) they fall to {c('lin_none_heavy', 'i_error'):.2f} and "
            f"{c('lin_none_heavy', 'servo_voltage'):.2f}: that is the cause. The thesis's −0.29 and +0.05 say its z "
            "drive did not carry the cutting load in the PMAC's integral term — a stiffer axis or a disturbance "
            "larger than the load change; the text does not say which. The encoder row's sign is the axis "
            "convention (z up here). The Butterworth-filtered force correlates "
            f"{_more(abs(c('lin_none', 'filtered_force')), abs(c('lin_none', 'unfiltered_force')), 'more', 'less')} "
            f"strongly than the raw one here ({c('lin_none', 'filtered_force'):.2f} vs {c('lin_none', 'unfiltered_force'):.2f}; "
            "thesis −0.51 vs −0.48). Both are the tooth-pass pulse train read at the profile's grid points "
            f"(2 µm = {2e-3 / (100.0 / 60.0) * 1e3:.2f} ms apart against a {60e3 / 20_000:.1f} ms tooth period), "
            f"where the raw force spreads {ex('lin_none', 'raw_grid_std_n'):.2f} N and the filtered one "
            f"{ex('lin_none', 'butter_grid_std_n'):.2f} N, while their per-revolution means correlate alike "
            f"({ex('lin_none', 'raw_rev_mean_r'):.3f} and {ex('lin_none', 'butter_rev_mean_r'):.3f}): the order of the "
            "two rows is set by which part of each pulse the grid lands on (the filter's delay and ringing "
            "move it), not by the filtering of the trend, so it says nothing about either rig.",
        ]
    if {"lin_defl", "lin_defl_tool2"} <= set(results[min(results)]):
        single = sum(1 for s in results if "lin_defl_tool2" in results[s]
                     and results[s]["lin_defl_tool2"]["extra"]["flutes_cutting"] < 2)
        out += [
            f"* **Tool 2.** The second tool is stiffer ({TOOL2_NORMAL_N_PER_M:,.0f} against "
            f"{TABLE1_MEASURED_N_PER_M:,.0f} N/m, Fig. 6's mean) and has its own seeded runout phase: at "
            f"{single} of {len(results)} seeds one of its flutes does not cut at 5 µm per tooth. Its compensated "
            f"slot error is {err('lin_defl_tool2'):.1f} µm against tool 1's {err('lin_defl'):.1f} µm.",
        ]
    if "lin_none_20krpm" in results[min(results)]:
        offs = flute_radial_offsets_um(2, mp.f("tool.runout_um"), mp.f("tool.runout_phase_deg"), 0.0,
                                       mp.f("tool.tilt_deg"))
        ft = ex("lin_none_20krpm", "feed_per_tooth_um")
        f1 = ex("lin_none_20krpm", "flute_force_n", 1)
        line = ex("lin_none_20krpm", "force_line_hz")
        out += [
            f"* **Doubling the spindle speed.** At 20,000 rpm the feed per tooth ({ft:.2f} µm) is "
            f"{_more(ft, abs(offs[0] - offs[1]), 'larger', 'smaller')} than the runout step between the flutes "
            f"({abs(offs[0] - offs[1]):.2f} µm along the feed), so flute 1 carries {f1:.2f} N and the strongest "
            f"line of F_z is at {line:.0f} Hz. The row's target is the line the flutes that cut give, counted "
            "from the pass log, not the flutes the tool has.",
        ]
    return [*out, ""]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=10, help="number of seeds (default 10)")
    ap.add_argument("--first-seed", type=int, default=1, help="first seed (default 1)")
    ap.add_argument("--only", nargs="*", help="run only these (names: " + ", ".join(RUNS) + ")")
    ap.add_argument("--out", type=Path, default=REPO / "out" / "validation", help="run cache and default output")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--write-docs", action="store_true", help="write docs/validation.md and docs/img/ (else --out/doc)")
    ap.add_argument("--cached-only", action="store_true", help="write the document from the cached runs, run nothing")
    args = ap.parse_args()
    if args.seeds < 1:
        ap.error(f"--seeds must be >= 1, got {args.seeds}")
    names = args.only or list(RUNS)
    unknown = [n for n in names if n not in RUNS]
    if unknown:
        ap.error(f"unknown runs {unknown}; known: {', '.join(RUNS)}")
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    t0 = time.perf_counter()
    results = run_all(names, seeds, args.out, args.workers, cached_only=args.cached_only)
    results = {s: r for s, r in results.items() if r}
    if not results:
        print("no runs to write a document from", file=sys.stderr)
        return 1
    doc_dir = REPO / "docs" if args.write_docs else args.out / "doc"
    doc_dir.mkdir(parents=True, exist_ok=True)
    plots(results, args.out, doc_dir / "img")
    write_cmd = f"python tools/validate.py --seeds {args.seeds}" + (
        f" --first-seed {args.first_seed}" if args.first_seed != 1 else "") + (" --write-docs" if args.write_docs else "")
    (doc_dir / "validation.md").write_text(document(results, write_cmd) + "\n")
    print(f"wrote {doc_dir / 'validation.md'} from {len(names)} runs × {len(seeds)} seeds "
          f"in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
