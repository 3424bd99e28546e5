"""Measurements behind docs/daq.md: Butterworth cut-off, capture variants, DAQ sample rate.

Run ``python tools/daq_capture_demo.py`` (about half a minute). It prints the markdown
tables quoted in docs/daq.md and writes the figures ``daq_cutoff.png`` and ``daq_capture.png``
into ``out/daq/`` (``--out DIR``; ``--write-docs``: into docs/img, what a commit that updates the
docs does). Everything is seeded: the numbers are reproducible.

Signals: :func:`firmware_sim.dsp.synthetic_pulse_train_n`, two flutes with peaks 7 N and
5 N (Fig. 12: −1…7 N, unequal flutes) at 10,000 rpm (tooth pass 333 Hz), half-sine pulses
engaged over a fraction ``duty`` of the tooth period. "Load cell" adds a lightly damped
mode (3 kHz, ζ = 0.03: the order of a Kistler 9257-type dynamometer carrying a small
workpiece, an assumption) simulated at 200 kHz, and white noise σ = 0.05 N.
"""

from __future__ import annotations

import argparse
import itertools
import sys
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import numpy.typing as npt
from scipy import signal

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bridge.experiments.doc_tools import DocToolError, add_output_args, output_dir, progress  # noqa: E402
from firmware_sim.base import Params  # noqa: E402
from firmware_sim.daq import Daq  # noqa: E402
from firmware_sim.dsp import SlidingMax, SosFilter, butter_lowpass_sos, synthetic_pulse_train_n  # noqa: E402
from firmware_sim.testing import ArrayInputs, CollectOutputs  # noqa: E402
from protocols.converter import Converter16  # noqa: E402
from protocols.frames import Command, Control, Mode  # noqa: E402
from protocols.wires import thesis_harness  # noqa: E402

ArrayF = npt.NDArray[np.float64]
RPM = 10_000.0
PEAKS_N = (7.0, 5.0)
TRUE_PEAK_N = max(PEAKS_N)
FS_HZ = 10_000.0
FINE_HZ = 200_000.0
RES_HZ = 3_000.0
RES_ZETA = 0.03
NOISE_N = 0.05
DUTIES = (0.3, 0.5, 0.75, 1.0)
CUTOFFS_HZ = (500, 700, 800, 900, 1000, 1100, 1200, 1300, 1400, 1500, 2000, 2500, 3000, 4000)


def load_cell_force_n(duration_s: float, duty: float, resonance: bool, seed: int) -> ArrayF:
    """Force seen at the DAQ's 10 kHz samples: the pulse train, optionally through the mode + noise."""
    t_fine = np.arange(round(duration_s * FINE_HZ)) / FINE_HZ
    f = synthetic_pulse_train_n(t_fine, RPM, PEAKS_N, duty, phase_rev=0.123)
    if resonance:
        wn = 2 * np.pi * RES_HZ
        b, a, _ = signal.cont2discrete(([wn**2], [1.0, 2 * RES_ZETA * wn, wn**2]), 1 / FINE_HZ, method="bilinear")
        f = signal.lfilter(np.ravel(b), a, f)
    step = round(FINE_HZ / FS_HZ)
    out = f[::step]
    if resonance:
        out = out + np.random.default_rng(seed).normal(0.0, NOISE_N, out.size)
    return np.asarray(out)


def captured_level(force_n: ArrayF, cutoff_hz: float, settle_s: float = 0.05) -> tuple[float, float]:
    """(mean, ripple) of the improved capture (max over one revolution) after Butterworth + |·|, relative error."""
    bw = SosFilter(butter_lowpass_sos(5, cutoff_hz, FS_HZ))
    cap = SlidingMax(round(60.0 / RPM * FS_HZ))
    y = cap.process(np.abs(bw.process(force_n)))[round(settle_s * FS_HZ):]
    return float(y.mean() / TRUE_PEAK_N - 1.0), float((y.max() - y.min()) / TRUE_PEAK_N)


def cutoff_study(quiet: bool = False) -> tuple[dict[tuple[int, float, bool], float], int]:
    res: dict[tuple[int, float, bool], float] = {}
    cases = list(itertools.product(DUTIES, (False, True)))
    for duty, resonance in progress(cases, "Butterworth cut-off study", len(cases), quiet=quiet, unit="case"):
        f = load_cell_force_n(0.3, duty, resonance, seed=7)
        for fc in CUTOFFS_HZ:
            res[(fc, duty, resonance)] = captured_level(f, fc)[0]
    worst = {fc: max(abs(res[(fc, d, r)]) for d in DUTIES for r in (False, True)) for fc in CUTOFFS_HZ}
    best = min(worst, key=lambda fc: worst[fc])
    print("\n### Captured peak vs Butterworth cut-off (relative error of the mean captured level)\n")
    head = " | ".join(f"D={d:g} {'lc' if r else 'clean'}" for d in DUTIES for r in (False, True))
    print(f"| cut-off Hz | {head} | worst |")
    print("|" + "---|" * (2 + 2 * len(DUTIES)))
    for fc in CUTOFFS_HZ:
        cells = " | ".join(f"{100 * res[(fc, d, r)]:+.1f} %" for d in DUTIES for r in (False, True))
        print(f"| {fc} | {cells} | {100 * worst[fc]:.1f} % |")
    print(f"\nsmallest worst-case error: {best} Hz ({100 * worst[best]:.1f} %)")
    for fc in (best,):
        sos = butter_lowpass_sos(5, fc, FS_HZ)
        _, h = signal.sosfreqz(sos, worN=[333.3, 666.7, 1000.0, 1333.3, RES_HZ, 4500.0], fs=FS_HZ)
        _, gd = signal.group_delay(signal.sos2tf(sos), w=[1.0, 333.3], fs=FS_HZ)
        print(f"fc = {fc} Hz: |H| at 333/667/1000/1333 Hz = "
              + ", ".join(f"{abs(x):.3f}" for x in h[:4])
              + f"; at {RES_HZ:g} Hz {20 * np.log10(abs(h[4])):.1f} dB; at 4.5 kHz {20 * np.log10(abs(h[5])):.0f} dB;"
              + f" group delay at DC {gd[0] / FS_HZ * 1e3:.2f} ms, at 333 Hz {gd[1] / FS_HZ * 1e3:.2f} ms")
    return res, best


def run_daq(force_n: ArrayF, sample_hz: float, values: dict[str, float | str | bool],
            duration_s: float) -> tuple[Mapping[str, ArrayF], Daq]:
    """The whole Daq device on a 10 kHz force record (machine side), in 1 ms advance steps."""
    h = thesis_harness(daq_sample_hz=sample_hz)
    volts = Converter16().quantize(np.stack([0 * force_n, 0 * force_n, force_n / h.wire("force").units_per_volt], 1))
    daq = Daq(Params(Daq.PARAMS, {"daq.sample_hz": sample_hz, **values}), h)
    out = CollectOutputs()
    daq.on_event(0, Control(Command.START, Mode.DEFLECTION, 0, 0), out)
    inputs = ArrayInputs(h, {"force": volts})
    for t in range(1_000_000, round(duration_s * 1e9) + 1, 1_000_000):
        daq.advance(t, inputs, out)
    return daq.logs(), daq


def capture_study(plot_dir: Path | None) -> None:
    dur = 0.6
    t = np.arange(round(dur * FS_HZ) + 50) / FS_HZ
    # depth ramp then a drop: the force scales 0.3 -> 1 -> 0.6 of the pulse train
    env = np.interp(t, [0.0, 0.25, 0.4, 0.401, dur + 1], [0.3, 1.0, 1.0, 0.6, 0.6])
    f = env * synthetic_pulse_train_n(t, RPM, PEAKS_N, 0.5, phase_rev=0.123)
    logs = {v: run_daq(f, FS_HZ, {"daq.capture": v}, dur)[0] for v in ("old", "improved")}
    print("\n### Old vs improved capture (steady part 0.30-0.40 s, true peak 7 N)\n")
    print("| variant | captured mean | captured min | filtered mean | filtered ripple p-p | time to follow the 40 % drop |")
    print("|---|---|---|---|---|---|")
    for v, lg in logs.items():
        ts = lg["daq_t_s"]
        s = (ts >= 0.30) & (ts < 0.40)
        c, fl = lg["daq_captured_n"][s], lg["daq_filtered_n"][s]
        after = (ts > 0.401) & (lg["daq_captured_n"] <= 0.6 * TRUE_PEAK_N * 1.02)
        follow = ts[np.argmax(after)] - 0.401 if after.any() else float("nan")
        print(f"| {v} | {c.mean():.2f} N ({100 * (c.mean() / TRUE_PEAK_N - 1):+.1f} %) | {c.min():.2f} N | "
              f"{fl.mean():.2f} N ({100 * (fl.mean() / TRUE_PEAK_N - 1):+.1f} %) | {fl.max() - fl.min():.2f} N | "
              f"{1e3 * follow:.1f} ms |")
    if plot_dir is None:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(9, 6.5))
    ax = axes[0]
    lg = logs["old"]
    ts = lg["daq_t_s"]
    w = (ts >= 0.30) & (ts < 0.33)
    ax.plot(ts[w] * 1e3, lg["daq_butter_n"][w], color="0.6", lw=0.8, label="Butterworth output")
    ax.plot(ts[w] * 1e3, lg["daq_captured_n"][w], label="old: peak hold, 10 ms reset timer")
    ax.plot(ts[w] * 1e3, logs["improved"]["daq_captured_n"][w], label="improved: max over 1 revolution")
    ax.set_xlabel("time (ms)")
    ax.set_ylabel("F_z (N)")
    ax.set_title("Maximum-force capture on a two-flute pulse train (7 N / 5 N, 10,000 rpm)")
    ax.legend(loc="lower right", fontsize=8)
    ax = axes[1]
    for v, lg2 in logs.items():
        ax.plot(lg2["daq_t_s"], lg2["daq_prediction_um"], label=f"{v}: predicted deflection (filtered)")
    ax.plot(t, env * TRUE_PEAK_N * 1e6 / 419_565.0, "k--", lw=0.8, label="true peak / k_n")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("δ̂ (µm)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(plot_dir / "daq_capture.png", dpi=110)
    plt.close(fig)


def rate_study(quiet: bool = False) -> None:
    dur = 0.4
    t = np.arange(round(dur * FS_HZ) + 50) / FS_HZ
    f = synthetic_pulse_train_n(t, RPM, PEAKS_N, 0.5, phase_rev=0.123)
    print("\n### Captured peak vs DAQ sample rate (improved capture, D = 0.5, clean, after 0.15 s)\n")
    print("| sample rate Hz | cut-off used Hz | samples/rev | captured mean | captured min |")
    print("|---|---|---|---|---|")
    rates = (752.0, 1000.0, 2273.0, 5000.0, 10_000.0)
    for fs in progress(rates, "DAQ sample-rate study", len(rates), quiet=quiet, unit="rate"):
        lg, daq = run_daq(f, fs, {"daq.capture": "improved"}, dur)
        s = lg["daq_t_s"] >= 0.15
        c = lg["daq_captured_n"][s]
        print(f"| {fs:g} | {daq.cutoff_hz:g} | {fs * 60 / RPM:.1f} | {c.mean():.2f} N ({100 * (c.mean() / TRUE_PEAK_N - 1):+.1f} %) "
              f"| {c.min():.2f} N |")


def cutoff_plot(res: dict[tuple[int, float, bool], float], best: int, plot_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for duty in DUTIES:
        for resonance, ls in ((False, "-"), (True, "--")):
            ax.plot(CUTOFFS_HZ, [100 * res[(fc, duty, resonance)] for fc in CUTOFFS_HZ], ls, marker=".",
                    label=f"D = {duty:g}{' + load cell' if resonance else ''}")
    ax.axhspan(-3, 3, color="0.9")
    ax.axvline(best, color="k", lw=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("Butterworth cut-off (Hz), 5th order, 10 kHz")
    ax.set_ylabel("captured peak error (%)")
    ax.set_title("Captured maximum vs cut-off (two-flute train, 333 Hz tooth pass)")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(plot_dir / "daq_cutoff.png", dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-plots", action="store_true", help="print the tables only")
    add_output_args(ap, "daq")
    args = ap.parse_args(argv)
    try:
        plot_dir = None if args.no_plots else output_dir(args)
    except DocToolError as exc:
        print(f"daq_capture_demo: error: {exc}", file=sys.stderr)
        return 2
    res, best = cutoff_study(args.quiet)
    if plot_dir is not None:
        cutoff_plot(res, best, plot_dir)
    capture_study(plot_dir)
    rate_study(args.quiet)
    if plot_dir is not None:
        print(f"\nfigures in {plot_dir}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
