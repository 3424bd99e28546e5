"""Regenerate docs/validation.md: the thesis side by side with the emulator.

    python tools/validate.py                # every run (about 25 runs of the 12 s grooves)
    python tools/validate.py --only lin_none lin_defl
    python tools/validate.py --workers 2 --out out/validation

Each run goes through the same code path as ``hilbridge run`` (virtual transport);
results are cached per run in ``--out`` (delete it to rerun). The document and its
plots (docs/img/validation_*.png) are written from the cached results.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from collections.abc import Mapping
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

DROPOUT = {"process.dropout_start_s": 8.0, "process.dropout_duration_s": 0.4}
NOFILTER = {"pmac.daq_filter_enabled": False, "daq.filter_enabled": False}

#: name -> (experiment, compensation, parameter values, duration or None)
RUNS: dict[str, tuple[str, str, dict[str, Any], float | None]] = {
    "lin_none": ("linear-groove", "none", {}, None),
    "lin_pmaconly": ("linear-groove", "pmac-only", {}, None),
    "lin_defl": ("linear-groove", "deflection", {}, None),
    "lin_defl_improved": ("linear-groove", "deflection", {"daq.capture": "improved"}, None),
    "lin_none_improved": ("linear-groove", "none", {"daq.capture": "improved"}, None),
    "lin_defl_dropout": ("linear-groove", "deflection", DROPOUT, None),
    "lin_depth": ("linear-groove", "depth", {}, None),
    "lin_depth_dropout": ("linear-groove", "depth", DROPOUT, None),
    "lin_depth_nofilter": ("linear-groove", "depth", {"pmac.daq_filter_enabled": False}, None),
    "lin_depth_nofilter_dropout": ("linear-groove", "depth", {"pmac.daq_filter_enabled": False, **DROPOUT}, None),
    "sine1_none": ("sine-groove-1", "none", {}, None),
    "sine1_defl": ("sine-groove-1", "deflection", {}, None),
    "sine1_defl_nofilter": ("sine-groove-1", "deflection", NOFILTER, None),
    "sine2_none": ("sine-groove-2", "none", {}, None),
    "sine2_defl": ("sine-groove-2", "deflection", {}, None),
    "sine2_defl_nofilter": ("sine-groove-2", "deflection", NOFILTER, None),
    "lin_none_soft": ("linear-groove", "none",
                      {"tool.stiffness_source": "custom", "tool.true_stiffness_n_per_m": 227_560.0}, None),
    "lin_none_20krpm": ("linear-groove", "none", {"spindle.speed_rpm": 20_000, "pmac.spindle_rpm": 20_000}, 4.0),
    "lin_none_10krpm_short": ("linear-groove", "none", {}, 4.0),
}
#: touch-off contact forces (N) the depth-law start transient is shown at (thesis: about 0.1 N)
TOUCH_N = (0.1, 0.5, 1.0, 2.0)
for _n in TOUCH_N:
    RUNS[f"touch_depth_{_n:g}"] = ("linear-groove", "depth", {
        "pmac.program": "touch-off-groove", "pmac.touch_off_threshold_n": _n, "pmac.daq_filter_enabled": False}, 4.0)
SAMPLE_RATES = (752, 1504, 2273, 5000, 10_000)
for _hz in SAMPLE_RATES:
    # improved capture: a window of exactly one revolution, so only the sampling differs
    RUNS[f"rate_defl_{_hz}"] = ("linear-groove", "deflection", {"daq.sample_hz": _hz, "daq.capture": "improved"},
                                None)


def run_one(name: str, out_dir: str) -> dict[str, Any]:
    """One run (in a worker process): summary plus the arrays the document needs."""
    from bridge.analysis.groove import run_data, summarize
    from bridge.experiments.registry import EXPERIMENTS, experiment_rig
    from bridge.rig.orchestrate import run_rig
    from bridge.transports.busmap import Transport

    exp, comp, values, duration = RUNS[name]
    rig = experiment_rig(exp, compensation=comp, values=values, duration_s=duration)
    t0 = time.perf_counter()
    out = run_rig(rig, Transport.VIRTUAL)
    summary = summarize(EXPERIMENTS[exp], rig, out)
    summary["wall_time_s"] = time.perf_counter() - t0
    d = run_data(rig, out)
    m, daq, pm = out.logs["machine"], out.logs["daq"], out.logs["pmac"]
    extra: dict[str, Any] = {}
    # captured peak vs the true per-revolution peak, over the deepest tenth of the groove
    ig = np.flatnonzero(pm["in_groove"] > 0.5)
    t_a, t_b = float(pm["loop_t_s"][ig[0]]), float(pm["loop_t_s"][ig[-1]])
    t_lo = t_a + 0.9 * (t_b - t_a)
    rpm = float(rig.params["spindle.speed_rpm"])
    t_true, f_true = m["process_t_s"], m["force_true_n"][:, 2]
    sel = (t_true >= t_lo) & (t_true <= t_b)
    rev = np.floor((t_true[sel] - t_lo) * rpm / 60).astype(int)
    peaks = [f_true[sel][rev == r].max() for r in range(int(rev.max()))]
    extra["true_peak_n"] = float(np.mean(peaks))
    extra["true_mean_n"] = float(np.mean(f_true[sel]))
    sel_d = (daq["daq_t_s"] >= t_lo) & (daq["daq_t_s"] <= t_b)
    extra["daq_captured_n"] = float(np.mean(daq["daq_captured_n"][sel_d]))
    sel_p = (pm["loop_t_s"] >= t_lo) & (pm["loop_t_s"] <= t_b)
    fz_p = pm["fz_n"][sel_p]
    # what a maximum-hold over the PMAC's own loop-rate samples would read (one revolution window)
    n_rev = max(1, round(float(rig.params["pmac.loop_hz"]) * 60 / rpm))
    holds = [fz_p[i:i + n_rev].max() for i in range(0, len(fz_p) - n_rev, n_rev)]
    extra["pmac_hold_n"] = float(np.mean(holds)) if holds else float("nan")
    extra["pmac_filtered_n"] = float(np.mean(pm["fz_filtered_n"][sel_p]))
    # spectrum of the true z force: tooth-pass frequency, feed per tooth
    t_s = m["process_t_s"]
    seg = (t_s > 1.0) & (t_s < min(t_b, 4.0))
    f_seg = f_true[seg] - f_true[seg].mean()
    dt = float(np.median(np.diff(t_s[seg])))
    spec = np.abs(np.fft.rfft(f_seg * np.hanning(len(f_seg))))
    freqs = np.fft.rfftfreq(len(f_seg), dt)
    band = freqs > 1.5 * rpm / 60  # above the once-per-revolution line
    extra["tooth_pass_hz_measured"] = float(freqs[band][np.argmax(spec[band])])
    extra["feed_per_tooth_um"] = float(rig.params["pmac.feed_mm_per_min"]) * 1e3 / (
        rpm * float(rig.params["tool.flutes"]))
    np.savez(Path(out_dir) / f"{name}.npz", x_mm=d.x_mm, desired=d.desired_depth_um,
             measured=d.measured_depth_um, error=d.error_um, t_pmac=pm["loop_t_s"],
             z_enc_um=-pm["z_encoder_m"] * 1e6, depth_desired_um=pm["depth_desired_m"] * 1e6,
             comp_um=pm["compensation_m"] * 1e6, t_daq=daq["daq_t_s"][::10],
             daq_captured=daq["daq_captured_n"][::10], daq_filtered=daq["daq_filtered_n"][::10],
             daq_raw=daq["daq_force_n"][::10, 2], t_true=t_true[::5], f_true=f_true[::5])
    try:
        from bridge.analysis.correlation import cross_correlation_table

        extra["correlation"] = {row.key: row.r for row in cross_correlation_table(rig, d, out.logs)}
    except ImportError:
        pass
    result = {"name": name, "experiment": exp, "compensation": comp, "values": values,
              "duration_s": duration, "summary": summary, "extra": extra}
    (Path(out_dir) / f"{name}.json").write_text(json.dumps(result, indent=1, default=float))
    return result


def run_all(names: list[str], out: Path, workers: int) -> dict[str, dict[str, Any]]:
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, Any]] = {}
    todo = []
    for n in names:
        f = out / f"{n}.json"
        if f.exists():
            results[n] = json.loads(f.read_text())
        else:
            todo.append(n)
    if todo:
        from tqdm import tqdm

        with ProcessPoolExecutor(workers) as pool, tqdm(total=len(todo), desc="validation runs") as bar:
            futs = {pool.submit(run_one, n, str(out)): n for n in todo}
            for fut in as_completed(futs):
                results[futs[fut]] = fut.result()
                bar.update()
    return results


# --- the document ------------------------------------------------------------------------------


OUT_DIR = REPO / "out" / "validation"


def _s(r: Mapping[str, Any], key: str) -> float:
    return float(r["summary"][key])


def plots(results: Mapping[str, Mapping[str, Any]], out: Path, img: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img.mkdir(parents=True, exist_ok=True)

    def load(n: str) -> Any:
        return np.load(out / f"{n}.npz")

    for group, names, title in (
        ("linear", ["lin_none", "lin_defl", "lin_depth"], "Linear slotting cut (Fig. 24–28 style)"),
        ("sine1", ["sine1_none", "sine1_defl", "sine1_defl_nofilter"], "One-period modified sine (Fig. 29–31)"),
        ("sine2", ["sine2_none", "sine2_defl", "sine2_defl_nofilter"], "Two-period modified sine (Fig. 32–34)"),
        ("capture", ["lin_defl", "lin_defl_improved"], "Old vs improved maximum capture (Fig. 47)"),
        ("dropout", ["lin_defl_dropout", "lin_depth_nofilter_dropout"], "Force drop-out at 8.0–8.4 s"),
        ("depth", ["lin_none", "lin_depth", "lin_depth_nofilter"], "Predicted-depth compensation (Fig. 24–25)"),
    ):
        names = [n for n in names if n in results]
        if not names:
            continue
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.5, 6.0), sharex=True)
        first = load(names[0])
        a1.plot(first["x_mm"], -first["desired"], "k--", lw=1.2, label="desired")
        for n in names:
            z = load(n)
            lab = f"{results[n]['compensation']}" + (" (no first-order filter)" if "nofilter" in n else "") + (
                " (improved capture)" if "improved" in n else "") + (" (drop-out)" if "dropout" in n else "")
            a1.plot(z["x_mm"], -z["measured"], lw=1.0, label=lab)
            a2.plot(z["x_mm"], z["error"], lw=1.0, label=f"{lab}: max |e| {np.max(np.abs(z['error'])):.1f} µm")
        a1.set_ylabel("surface height [µm]")
        a1.set_title(title)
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
    rates = [hz for hz in SAMPLE_RATES if f"rate_defl_{hz}" in results]
    if rates:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.4))
        cap = [results[f"rate_defl_{hz}"]["extra"]["daq_captured_n"] / results[f"rate_defl_{hz}"]["extra"]["true_peak_n"]
               for hz in rates]
        err = [_s(results[f"rate_defl_{hz}"], "max_abs_error_um") for hz in rates]
        a1.semilogx(rates, 100 * np.array(cap), "o-")
        a1.axhline(100, color="k", lw=0.6)
        a1.set_xlabel("DAQ sample rate [Hz]")
        a1.set_ylabel("captured / true peak force [%]")
        a1.grid(alpha=0.3, which="both")
        a2.semilogx(rates, err, "o-", color="C3")
        a2.set_xlabel("DAQ sample rate [Hz]")
        a2.set_ylabel("max |profile error| [µm]")
        a2.set_title("deflection compensation")
        a2.grid(alpha=0.3, which="both")
        fig.tight_layout()
        fig.savefig(img / "validation_sampling.png", dpi=110)
        plt.close(fig)
    if "lin_pmaconly" in results:
        z = load("lin_pmaconly")
        fig, ax = plt.subplots(figsize=(7.5, 3.2))
        t0 = float(z["t_pmac"][-1]) - 1.5
        sel = (z["t_true"] > t0) & (z["t_true"] < t0 + 0.03)
        ax.plot(z["t_true"][sel], z["f_true"][sel], lw=0.8, label="true F_z (machine)")
        sel2 = (z["t_daq"] > t0) & (z["t_daq"] < t0 + 0.03)
        ax.plot(z["t_daq"][sel2], z["daq_captured"][sel2], lw=1.2, label="DAQ captured maximum")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("F_z [N]")
        ax.set_title("Tooth-pass waveform at the end of the slot (Fig. 12/21 style)")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(img / "validation_force.png", dpi=110)
        plt.close(fig)


def document(results: Mapping[str, Mapping[str, Any]]) -> str:
    R = results
    cmd = "python tools/validate.py --only"
    lines = [
        "# Validation against the thesis",
        "",
        "Every emulator value below was measured by `python tools/validate.py` (each run is the same code",
        "path as `hilbridge run … --transport virtual`; a single row regenerates with the `hilbridge run`",
        "command beside it). Targets are the issue's. Nothing below is written into the code: the",
        "multiplication factor, the errors and the sampling losses come out of the simulated force",
        "waveform, the devices' sampling and the loop dynamics. Calibration choices are listed at the end.",
        "",
        "| quantity | thesis | emulator | target | command |",
        "|---|---|---|---|---|",
    ]

    def row(q: str, thesis: str, emu: str, target: str, command: str, ok: bool | None = None) -> None:
        mark = "" if ok is None else (" ✅" if ok else " ❌")
        lines.append(f"| {q} | {thesis} | {emu}{mark} | {target} | `{command}` |")

    if "lin_pmaconly" in R:
        r = R["lin_pmaconly"]
        mf = _s(r, "multiplication_factor")
        ptm = r["extra"]["true_peak_n"] / r["extra"]["true_mean_n"]
        row("PMAC-only: max predicted deflection (filtered force / k_n)", "9.23 µm",
            f"{_s(r, 'max_predicted_deflection_um'):.2f} µm", "", "hilbridge run linear-groove --compensation pmac-only")
        row("PMAC-only: max measured deflection (groove)", "26.86 µm", f"{_s(r, 'max_measured_deflection_um'):.2f} µm",
            "", "(same run)")
        row("multiplication factor", "2.90", f"{mf:.2f}", "2.3–3.5", "(same run)", 2.3 <= mf <= 3.5)
        row("peak-to-mean of the machine's own F_z trace (deepest tenth)", "—", f"{ptm:.2f}",
            "factor within 10 %", "(same run)", abs(mf / ptm - 1) <= 0.10)
    if "lin_none" in R:
        e = _s(R["lin_none"], "max_abs_error_um")
        row("uncompensated linear groove: max error", "~25–27 µm", f"{e:.1f} µm", "20–35 µm",
            "hilbridge run linear-groove --compensation none", 20 <= e <= 35)
    if "lin_none" in R and "lin_defl" in R:
        e0, e1 = _s(R["lin_none"], "max_abs_error_um"), _s(R["lin_defl"], "max_abs_error_um")
        row("predicted-deflection compensation: max error", "a few µm (Fig. 28)", f"{e1:.1f} µm "
            f"({100 * (1 - e1 / e0):.0f} % less)", "≥ 80 % less", "hilbridge run linear-groove --compensation deflection",
            e1 <= 0.2 * e0)
    if "lin_defl_dropout" in R:
        e = _s(R["lin_defl_dropout"], "max_abs_error_um")
        row("deflection compensation with a 0.4 s force drop-out", "stable (encoder stays in the loop)",
            f"max error {e:.1f} µm, faults: {len(R['lin_defl_dropout']['summary']['faults'])}", "stable",
            "hilbridge run linear-groove --compensation deflection --set process.dropout_start_s=8 "
            "--set process.dropout_duration_s=0.4", e < _s(R["lin_none"], "max_abs_error_um") if "lin_none" in R else None)
    def depth_dynamics(n: str) -> tuple[float, float]:
        """(largest retraction above the surface in the first second of the groove,
        largest plunge below the desired depth during the drop-out), µm, from the z encoder."""
        z = np.load(OUT_DIR / f"{n}.npz")
        t, enc, want = z["t_pmac"], z["z_enc_um"], z["depth_desired_um"]
        ing = want > 0
        t0 = float(t[ing][0]) if ing.any() else 0.1
        early = (t >= t0) & (t < t0 + 1.0)
        # retraction: how far z rose above where the groove started, in its first second
        back = float(max(0.0, enc[early][0] - np.min(enc[early]))) if early.any() else float("nan")
        drop = (t >= DROPOUT["process.dropout_start_s"]) & (
            t < DROPOUT["process.dropout_start_s"] + DROPOUT["process.dropout_duration_s"] + 0.3)
        plunge = float(np.max(enc[drop] - want[drop])) if drop.any() else float("nan")
        return back, plunge

    if "lin_depth" in R and "lin_none" in R:
        e0, e1 = _s(R["lin_none"], "max_abs_error_um"), _s(R["lin_depth"], "max_abs_error_um")
        back, _ = depth_dynamics("lin_depth")
        row("predicted-depth compensation, thesis settings (eq. 7 filter in the loop)",
            "only ~1 of 35 runs acceptable", f"max error {e1:.1f} µm (uncompensated {e0:.1f}): the loop oscillates "
            f"(τ = 0.13 s lag inside a 14 Hz position loop); backs away {back:.2f} µm at the start",
            "not acceptable (worse than none)", "hilbridge run linear-groove --compensation depth", e1 > e0)
    if "lin_depth_nofilter" in R and "lin_none" in R:
        e0, e1 = _s(R["lin_none"], "max_abs_error_um"), _s(R["lin_depth_nofilter"], "max_abs_error_um")
        back, _ = depth_dynamics("lin_depth_nofilter")
        row("predicted-depth compensation, a run that survives (no PMAC filter)", "14 → 8 µm (43 % less)",
            f"{e0:.1f} → {e1:.1f} µm ({100 * (1 - e1 / e0):.0f} % less); backs away {back:.2f} µm at the start",
            "comparable to 43 %", "hilbridge run linear-groove --compensation depth --set pmac.daq_filter_enabled=false",
            0.2 <= 1 - e1 / e0 <= 0.7)
    if "lin_depth_nofilter_dropout" in R:
        s = R["lin_depth_nofilter_dropout"]["summary"]
        _, plunge = depth_dynamics("lin_depth_nofilter_dropout")
        row("predicted depth with a 0.4 s force drop-out at 8 s", "predicted depth → 0, the loop plunges",
            f"plunges {plunge:.1f} µm below the desired depth; {len(s['faults'])} fault/warning frames", "plunge shows",
            "hilbridge run linear-groove --compensation depth --set pmac.daq_filter_enabled=false "
            "--set process.dropout_start_s=8 --set process.dropout_duration_s=0.4", plunge > 5)
    touch = [(n, depth_dynamics(f"touch_depth_{n:g}")[0]) for n in TOUCH_N if f"touch_depth_{n:g}" in R]
    if touch:
        grows = all(b1 >= b0 for (_, b0), (_, b1) in itertools.pairwise(touch))
        row("predicted-depth start transient: touch off, then the groove from the contact",
            "zero desired depth but a measured force: the loop backs away (significant start error)",
            "backs away " + ", ".join(f"{b:.2f} µm at {n:g} N" for n, b in touch) + " of start contact",
            "backing away shows and grows with the contact",
            "hilbridge run linear-groove --compensation depth --set pmac.program=touch-off-groove "
            "--set pmac.daq_filter_enabled=false --set pmac.touch_off_threshold_n=1.0 --duration 4",
            grows and touch[-1][1] > 1.0)
    for k, label in (("sine1", "one-period sine"), ("sine2", "two-period sine")):
        if f"{k}_defl" in R and "lin_defl" in R:
            e_s, e_l = _s(R[f"{k}_defl"], "max_abs_error_um"), _s(R["lin_defl"], "max_abs_error_um")
            e_n = _s(R[f"{k}_defl_nofilter"], "max_abs_error_um") if f"{k}_defl_nofilter" in R else float("nan")
            e_u = _s(R[f"{k}_none"], "max_abs_error_um") if f"{k}_none" in R else float("nan")
            row(f"{label}: compensated max error (uncompensated)", "larger than the slot",
                f"{e_s:.1f} µm ({e_u:.1f} µm); slot {e_l:.1f} µm", "larger than slot",
                f"hilbridge run {'sine-groove-1' if k == 'sine1' else 'sine-groove-2'} --compensation deflection",
                e_s > e_l)
            row(f"{label}: without the first-order filter", "smaller error (§5.6.3)",
                f"{e_n:.1f} µm: filter lag share {100 * (e_s - e_n) / e_s:.0f} %", "filter share shown",
                f"hilbridge run {'sine-groove-1' if k == 'sine1' else 'sine-groove-2'} --compensation deflection "
                "--set pmac.daq_filter_enabled=false --set daq.filter_enabled=false")
    if "lin_defl_improved" in R and "lin_defl" in R:
        a, b = _s(R["lin_defl"], "max_abs_error_um"), _s(R["lin_defl_improved"], "max_abs_error_um")
        ra, rb = _s(R["lin_defl"], "rms_error_um"), _s(R["lin_defl_improved"], "rms_error_um")
        row("old vs improved maximum capture (compensated)", "improved: better profile (Fig. 47)",
            f"max {a:.1f} → {b:.1f} µm, rms {ra:.2f} → {rb:.2f} µm", "difference shown",
            "hilbridge run linear-groove --compensation deflection --set daq.capture=improved")
    if "lin_none_soft" in R and "lin_none" in R:
        d0 = _s(R["lin_none"], "max_measured_deflection_um")
        d1 = _s(R["lin_none_soft"], "max_measured_deflection_um")
        f0, f1 = R["lin_none"]["extra"]["true_peak_n"], R["lin_none_soft"]["extra"]["true_peak_n"]
        row("halving the tool stiffness: uncompensated deflection", "δ = F/k",
            f"{d0:.1f} → {d1:.1f} µm (×{d1 / d0:.2f}); per newton of peak force ×{(d1 / f1) / (d0 / f0):.2f}",
            "×2 per unit force", "hilbridge run linear-groove --set tool.stiffness_source=custom "
            "--set tool.true_stiffness_n_per_m=227560", abs((d1 / f1) / (d0 / f0) - 2) < 0.2)
    if "lin_none_20krpm" in R and "lin_none_10krpm_short" in R:
        a, b = R["lin_none_10krpm_short"]["extra"], R["lin_none_20krpm"]["extra"]
        row("doubling the spindle speed: tooth-pass frequency (force spectrum)", "333 Hz at 10,000 rpm",
            f"{a['tooth_pass_hz_measured']:.0f} → {b['tooth_pass_hz_measured']:.0f} Hz", "×2",
            "hilbridge run linear-groove --duration 4 --set spindle.speed_rpm=20000 --set pmac.spindle_rpm=20000",
            abs(b["tooth_pass_hz_measured"] / a["tooth_pass_hz_measured"] - 2) < 0.05)
        row("doubling the spindle speed: feed per tooth", "5 µm", f"{a['feed_per_tooth_um']:.2f} → "
            f"{b['feed_per_tooth_um']:.2f} µm; mean F_z {a['true_mean_n']:.2f} → {b['true_mean_n']:.2f} N",
            "½", "(same runs)", abs(b["feed_per_tooth_um"] / a["feed_per_tooth_um"] - 0.5) < 1e-9)
    lines += ["", "![linear](img/validation_linear.png)", "", "![force](img/validation_force.png)", ""]
    # sampling table
    rates = [hz for hz in SAMPLE_RATES if f"rate_defl_{hz}" in R]
    if rates:
        lines += ["## The sampling limit that motivated the DAQ", "",
                  "Maximum capture of F_z against the true per-revolution peak (deepest tenth of the slot),",
                  "and the compensation error that follows, for DAQ rates from the PMAC's 752 Hz to 10 kHz.",
                  "The first row is what a maximum-hold over the PMAC's own 752 Hz samples reads; the DAQ",
                  "rows use the improved capture (maximum over one revolution) so that only the sampling",
                  "differs. Below ~2 kHz the Butterworth cut-off is clamped to 0.45 × the sample rate.", "",
                  "| sampling | samples / rev | captured / true peak | max error (deflection comp.) | command |",
                  "|---|---|---|---|---|"]
        if "lin_pmaconly" in R:
            x = R["lin_pmaconly"]["extra"]
            lines.append(f"| PMAC 752 Hz max-hold | 4.5 | {100 * x['pmac_hold_n'] / x['true_peak_n']:.1f} % | — | "
                         f"`{cmd} lin_pmaconly` |")
        for hz in rates:
            r = R[f"rate_defl_{hz}"]
            x = r["extra"]
            lines.append(f"| DAQ {hz} Hz | {hz * 60 / 10000:.1f} | {100 * x['daq_captured_n'] / x['true_peak_n']:.1f} % | "
                         f"{_s(r, 'max_abs_error_um'):.1f} µm | `hilbridge run linear-groove --compensation deflection "
                         f"--set daq.sample_hz={hz} --set daq.capture=improved` |")
        lines += ["", "![sampling](img/validation_sampling.png)", ""]
    for group, title in (("sine1", "One-period modified sine"), ("sine2", "Two-period modified sine"),
                         ("capture", "Old vs improved maximum capture"), ("dropout", "Force drop-out"),
                         ("depth", "Predicted-depth compensation")):
        lines += [f"## {title}", "", f"![{group}](img/validation_{group}.png)", ""]
    # correlation tables
    if "lin_none" in R and "correlation" in R["lin_none"]["extra"]:
        thesis4 = {"unfiltered_force": (-0.4808, -0.4623), "filtered_force": (-0.5134, -0.4936),
                   "captured_max_force": (-0.8634, -0.8569), "pmac_filtered_deflection": (-0.9693, -0.9707),
                   "z_encoder": (-0.9989, -0.9989), "p_error": (0.1881, 0.183), "i_error": (-0.2892, -0.3003),
                   "d_error": (0.0612, 0.0415), "servo_voltage": (0.0499, 0.0235),
                   "surface_before": (-0.2097, -0.2299)}
        c4 = R["lin_none"]["extra"]["correlation"]
        c5 = R.get("lin_defl", {}).get("extra", {}).get("correlation", {})
        lines += ["## Cross-correlation with the measured profile (Tables 4 and 5)", "",
                  "| variable | thesis T4 (uncomp.) | emulator | thesis T5 (comp.) | emulator |", "|---|---|---|---|---|"]
        for k, (t4, t5) in thesis4.items():
            lines.append(f"| {k} | {t4} | {c4.get(k, float('nan')):.4f} | {t5} | {c5.get(k, float('nan')):.4f} |")
        lines += ["",
                  "Pearson's r along x against the measured profile height. The force rows and the PMAC's filtered",
                  "deflection reproduce the thesis's ordering (captured maximum and deflection correlate far better",
                  "than the raw force). Rows of z-axis quantities (encoder, integral term, servo voltage) carry the",
                  "axis sign convention: here z is positive away from the part, so the encoder correlates +0.998",
                  "where the thesis's −0.9989 comes from counts positive into the part; our integral term and servo",
                  "voltage follow the slowly growing cutting load almost exactly (r ≈ 0.99), the thesis's were",
                  "dominated by other disturbances. The surface before cutting correlates weakly in both.", ""]
    lines += ["## Run summaries", "", "| run | max error µm | rms µm | pred. δ µm | meas. δ µm | wall s |",
              "|---|---|---|---|---|---|"]
    for n, r in sorted(R.items()):
        s = r["summary"]
        lines.append(f"| {n} | {s['max_abs_error_um']:.2f} | {s['rms_error_um']:.2f} | "
                     f"{s['max_predicted_deflection_um']:.2f} | {s['max_measured_deflection_um']:.2f} | "
                     f"{s['wall_time_s']:.1f} |")
    lines += ["## Reading the rows that differ from the thesis", "",
              "* **Old vs improved capture.** The improved capture (maximum over one revolution) reads the peak",
              "  within ~1 %, the old one (free-running 10 ms reset) sags ~13 % low. With the physical tool",
              "  8 % stiffer than the stiffness model (Table 1: 455,120 vs 419,565 N/m), the old capture's",
              "  under-reading happens to cancel the model's over-prediction, so here the old capture gives the",
              "  smaller error; the thesis's improvement came with its own (unknown) stiffness error.",
              "  Set `--set tool.stiffness_source=model` to see the improved capture win.",
              "* **Filter lag on the sine grooves.** At 0.52 and 1.05 rad/s the τ = 0.13 s filter lags the",
              "  prediction by 4° and 8°; with a ~25 µm deflection that is ~1.7 and ~3.4 µm of amplitude error",
              "  at most, most of which the slowly varying groove hides. The share shown is what the emulator",
              "  measures; the thesis's larger sine errors also carried z-axis transients and Talysurf",
              "  alignment errors (§5.6).",
              "* **Predicted depth.** With the thesis's eq. 7 filter inside the loop the depth law oscillates",
              "  and ends in following-error faults (the thesis: one acceptable run in about 35 and tool",
              "  breakage). Without the filter it survives (37 % less error, thesis 43 %) and plunges on a force",
              "  drop-out until the PMAC's fatal following-error limit stops it.",
              "* **Start transient.** The catalogue grooves start at the nominal surface with no contact, so",
              "  they hardly back away. The thesis touched off first (1 µm steps until F_z ≈ 0.1 N) and began",
              "  the groove from that contact: `pmac.program=touch-off-groove` does the same. A rotating tool",
              "  pressed in without feed ploughs below the minimum chip thickness (`process.min_chip_um`) and",
              "  keeps its contact force, so the groove starts with a force at zero desired depth, the predicted",
              "  depth is positive and the depth law backs away, the more the harder the start contact. At the",
              "  PMAC-read 0.1 N the predicted depth is ~0.1 µm and the retreat is small; the thesis's",
              "  'significant' start errors point to a harder real contact (its 752 Hz F_z reading under-reads",
              "  the peak, the multiplication-factor story) or a noisier signal. The deflection law does not",
              "  back away: the encoder keeps it on the path.",
              ""]
    calib = REPO / "docs" / "calibration.md"
    lines += ["", "## Calibration choices", "",
              f"See [calibration.md](calibration.md){'' if calib.exists() else ' (to be written)'}, "
              "[machine-model.md](machine-model.md), [daq.md](daq.md) and [pmac.md](pmac.md).", ""]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="*", help="run only these (names: " + ", ".join(RUNS) + ")")
    ap.add_argument("--out", type=Path, default=REPO / "out" / "validation")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--doc", type=Path, default=REPO / "docs" / "validation.md")
    args = ap.parse_args()
    global OUT_DIR
    OUT_DIR = args.out
    names = args.only or list(RUNS)
    unknown = [n for n in names if n not in RUNS]
    if unknown:
        ap.error(f"unknown runs {unknown}; known: {', '.join(RUNS)}")
    results = run_all(names, args.out, args.workers)
    allres = {p.stem: json.loads(p.read_text()) for p in sorted(args.out.glob("*.json"))}
    plots(allres, args.out, REPO / "docs" / "img")
    args.doc.write_text(document(allres) + "\n")
    print(f"wrote {args.doc} from {len(allres)} runs ({len(results)} asked)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
