"""Regenerate every number and figure of docs/validation-feed-drive.md (Tera et al. 2014).

Runs the cascade controller against the feed drive for both tunings (milling = factory,
forming = ASPIF) and writes, in the paper's figure order:

* ``feed_drive_load.png``        Fig. 7: the technological (static) torque, and the failsafe
* ``feed_drive_step_response.png`` Fig. 8: velocity step responses of the velocity loops
* ``feed_drive_positioning_error.png`` Fig. 9: positioning error of the 2 mm move
* ``feed_drive_velocity.png``    Fig. 10: velocity outputs, detail of the cruise
* ``feed_drive_hemisphere.png``  §4: path speed on the hemisphere contours (``--hemisphere``)

into ``out/feed-drive/`` (``--out DIR``; ``--write-docs``: into docs/img, what a commit that updates
the docs does), and prints the summaries as JSON (``--json FILE`` saves them). ``--sensitivity`` adds the
table of structural alternatives (docs, §"Sensitivity"). ``--runtime node`` runs through
``bridge.rig.orchestrate.run_rig`` (python-can virtual buses, the node runtime) instead of the bus-free
lock-step runner; the numbers are identical.

    python tools/feed_drive_report.py                       # step runs, plots (~10 s) -> out/feed-drive/
    python tools/feed_drive_report.py --hemisphere --sensitivity --json out/feed-drive/fd.json
    python tools/feed_drive_report.py --hemisphere --write-docs    # refresh docs/img
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bridge.analysis.feed_drive import (
    feed_drive_summary,
    hemisphere_summary,
    velocity_step_summary,
)
from bridge.experiments.doc_tools import DocToolError, add_output_args, output_dir
from bridge.experiments.feed_drive import (
    PRESETS,
    hemisphere_series,
    plot_hemisphere,
    plot_positioning_error,
    plot_static_torque,
    plot_velocity,
    plot_velocity_steps,
    step_series,
)
from firmware_sim.base import ParamValue
from firmware_sim.cascade import CascadeController, rig_params, run_bus_free
from firmware_sim.feed_drive import FeedDrive
from protocols.feed_drive_wires import feed_drive_harness

LABEL = {"milling": "tuned for milling (K_PP 40, K_PV 60)", "forming": "tuned for ASPIF (K_PP 4, K_PV 15)"}
Logs = Mapping[str, np.ndarray]
#: One step per run (set by main; the runs take 1–3 s each).
BAR: Any = None


def run(values: Mapping[str, ParamValue], runtime: str = "bus-free") -> tuple[Logs, Logs, Any, float]:
    """(controller logs, drive logs, params, wall seconds) of one run."""
    if BAR is not None:
        BAR.update(1)
    h = feed_drive_harness()
    t0 = time.perf_counter()
    if runtime == "node":
        from bridge.rig.config import make_rig
        from bridge.rig.orchestrate import run_rig
        from bridge.rig.specs import RigSpec
        from bridge.transports.busmap import Transport

        spec = RigSpec("feed-drive", {"pmac": "firmware_sim.cascade:CascadeController",
                                      "feed_drive": "firmware_sim.feed_drive:FeedDrive"}, lambda p: h)
        rig = make_rig(spec, values=dict(values))
        out = run_rig(rig, Transport.VIRTUAL)
        return out.logs["pmac"], out.logs["feed_drive"], rig.params, time.perf_counter() - t0
    p = rig_params(values)
    c, d = CascadeController(p, h), FeedDrive(p, h)
    run_bus_free(h, [c, d], 1 << 62)
    return c.logs(), d.logs(), p, time.perf_counter() - t0


def step_runs(runtime: str) -> dict[str, dict[str, Any]]:
    out = {}
    for t in ("milling", "forming"):
        c, d, p, wall = run({**PRESETS["feed-drive-step"], "pmac.tuning": t}, runtime)
        s = feed_drive_summary(c, d, p)
        s["wall_s"] = wall
        s["_params"] = p
        out[t] = {"c": c, "d": d, "summary": s}
    return out


def velocity_steps(runtime: str) -> dict[str, dict[str, Any]]:
    out = {}
    for t in ("milling", "forming"):
        vals = {"pmac.tuning": t, "pmac.program": "velocity-step", "pmac.move_start_s": 0.01, "pmac.settle_s": 0.25,
                "feed_drive.load_profile": "none"}
        c, d, p, _ = run(vals, runtime)
        out[t] = {"c": c, "d": d, "summary": velocity_step_summary(c, d, p)}
    return out


def failsafe_runs(runtime: str) -> dict[str, dict[str, Any]]:
    out = {}
    for name, final in (("at_limit_6.66", 6.66), ("one_ulp_above", math.nextafter(6.66, 7.0))):
        c, d, p, _ = run({"pmac.tuning": "milling", "feed_drive.paper_load_final_nm": final}, runtime)
        s = feed_drive_summary(c, d, p)
        out[name] = {"c": c, "d": d, "p": p, "summary": {k: s[k] for k in ("stopped_by_failsafe", "fault_t_s", "halt_t_s",
                                                                   "max_static_torque_nm", "end_t_s")}}
    return out


def hemisphere_runs(runtime: str) -> dict[str, dict[str, Any]]:
    """Both tunings on the hemisphere contours."""
    out = {}
    for t in ("milling", "forming"):
        c, d, p, wall = run({**PRESETS["forming-hemisphere"], "pmac.tuning": t}, runtime)
        s = hemisphere_summary(c, d, p)
        s["wall_s"] = wall
        out[t] = {"c": c, "d": d, "summary": s}
    return out


def _si_position_integral(tuning: str) -> dict[str, ParamValue]:
    """K_IP = 64 read as SI (1/s², always integrating) and K_DP = 0: the 'SI units' alternative.

    The controller's position integral is K_PP·K_IP·2⁻²³·Σe; an SI K_I = 64 1/s² is K_I·T·Σe,
    so K_IP = 64·T·2²³/K_PP (T = 250 µs). (K_DP = 500 s in SI would be absurd; it is dropped.)
    """
    kpp, kpv = (40.0, 60.0) if tuning == "milling" else (4.0, 15.0)
    return {"pmac.tuning": "custom", "pmac.k_pp": kpp, "pmac.k_pv": kpv, "pmac.k_dp": 0.0,
            "pmac.k_ip": 64.0 * 250e-6 * 2**23 / kpp, "pmac.integrate_at_rest_only": False}


def _si_parallel_pi(tuning: str) -> dict[str, ParamValue]:
    """The text's own convention for both loops: parallel gains, integrals per second (K_IP = 64 1/s²,
    like eq. 13's K_IV = K_PV/T_IV), PID on the error in the velocity loop too (b = 1, Fig. 6 "same
    structure"); K_DP dropped (read the same way it would multiply the velocity loop's gain by 501)."""
    return {**_si_position_integral(tuning), "pmac.velocity_setpoint_weight": 1.0}


_NO_LOAD: dict[str, ParamValue] = {"feed_drive.load_profile": "none"}
_FRICTIONLESS: dict[str, ParamValue] = {"feed_drive.friction_coefficient": 0.0, "feed_drive.preload_torque_nm": 0.0}

SENSITIVITY: dict[str, Any] = {
    "as built (I-P, c = 4, PMAC K_IP/K_DP, paper load)": {},
    "eq. 12 numerator c = 8": {"pmac.t_iv_numerator": 8.0},
    "eq. 12 numerator c = 16": {"pmac.t_iv_numerator": 16.0},
    "no load torque": {"feed_drive.load_profile": "none"},
    # the load settled before the move: 2 s = 8 forming position-loop time constants (1/K_PP = 0.25 s)
    "settled pre-load: 5.39 N·m from t = 0, move at 2 s, 6.66 N·m 0.2 s into it":
        {"pmac.move_start_s": 2.0, "feed_drive.paper_load_step_s": 2.2},
    "settled pre-load 6.66 N·m, no step in the move": {"pmac.move_start_s": 2.0, "feed_drive.paper_load_step_s": 0.0},
    "velocity feed-forward 1.0": {"pmac.velocity_ff": 1.0},
    "velocity feed-forward 1.0, no load": {"pmac.velocity_ff": 1.0, "feed_drive.load_profile": "none"},
    "velocity feed-forward 1.0, settled pre-load, 6.66 N·m 0.2 s into the move":
        {"pmac.velocity_ff": 1.0, "pmac.move_start_s": 2.0, "feed_drive.paper_load_step_s": 2.2},
    "velocity feed-forward 1.0, settled pre-load 6.66 N·m, no step":
        {"pmac.velocity_ff": 1.0, "pmac.move_start_s": 2.0, "feed_drive.paper_load_step_s": 0.0},
    "PI velocity loop (b = 1)": {"pmac.velocity_setpoint_weight": 1.0},
    "eq. 12 numerator 2.3 (Yaskawa Σ-II minimum)": {"pmac.t_iv_numerator": 2.3},
    "milling T_IV = 20 ms (Yaskawa factory Pn101)": {"pmac.t_iv_s": 0.02, "_only": "milling"},
    "position integral always on (PMAC Ixx34 = 0)": {"pmac.integrate_at_rest_only": False},
    "K_IP = 64 in SI (1/s², always on), K_DP = 0": _si_position_integral,
    "K_IP = 64 in SI, no load": lambda t: {**_si_position_integral(t), **_NO_LOAD},
    "text convention: SI parallel, PI velocity loop (b = 1)": _si_parallel_pi,
    "text convention, no load": lambda t: {**_si_parallel_pi(t), **_NO_LOAD},
    "velocity feed-forward 1.0, no load, no friction": {"pmac.velocity_ff": 1.0, **_NO_LOAD, **_FRICTIONLESS},
    "plant step 5 µs": {"feed_drive.plant_step_us": 5.0},
}


def sensitivity(runtime: str) -> list[dict[str, Any]]:
    rows = []
    for name, spec in SENSITIVITY.items():
        res = {}
        for t in ("milling", "forming"):
            if callable(spec):
                v = spec(t)
            else:
                v = {k: val for k, val in spec.items() if not k.startswith("_")}
                if spec.get("_only", t) != t:
                    v = {}
                v["pmac.tuning"] = t
            c, d, p, _ = run(v, runtime)
            res[t] = feed_drive_summary(c, d, p)
            res[t]["pre_move_error_um"] = pre_move_error_um(d, p)
        m, f = res["milling"], res["forming"]
        rows.append({
            "case": name,
            "err_milling_um": m["max_following_error_um"], "err_forming_um": f["max_following_error_um"],
            "ratio": f["max_following_error_um"] / m["max_following_error_um"],
            "end_milling_um": m["error_at_move_end_um"], "end_forming_um": f["error_at_move_end_um"],
            "osc_milling": m["velocity_oscillation_mm_per_min"], "osc_forming": f["velocity_oscillation_mm_per_min"],
            "over_milling_um": m["overshoot_um"], "over_forming_um": f["overshoot_um"],
            "ss_milling_um": m["steady_state_error_um"], "ss_forming_um": f["steady_state_error_um"],
            "pre_move_milling_um": m["pre_move_error_um"], "pre_move_forming_um": f["pre_move_error_um"],
        })
    return rows


def pre_move_error_um(logs_drive: Logs, params: Any, window_s: float = 0.1) -> float:
    """Largest |x| (µm) of the move axis over the ``window_s`` before the move starts (the
    reference is still at 0 then): how far from settled a pre-loaded axis is; NaN for a move at t = 0."""
    t0 = float(params["pmac.move_start_s"])
    t = logs_drive["t_s"]
    sel = (t >= t0 - window_s) & (t < t0)
    if t0 <= 0.0 or not sel.any():
        return float("nan")
    return float(np.max(np.abs(logs_drive[f"{params['pmac.move_axis']}_pos_mm"][sel]))) * 1e3


def load_at_rest(runtime: str) -> dict[str, Any]:
    """The paper's 5.39 N·m from t = 0 on a loop at rest (the move after the run's end): the push-back,
    and its closed form d·max|impulse response of 1/(s³ + ω_v·s² + a0·(1 + K_PP·T_d)·s + a0·K_PP)|."""
    from scipy import signal

    from firmware_sim.feed_drive import MASS_KG, axis_inertia_kg_m2

    j = axis_inertia_kg_m2("x", MASS_KG["x"])
    t_d = 500.0 * 250e-6 / 128.0
    out: dict[str, Any] = {}
    for t, (kpp, kpv) in (("milling", (40.0, 60.0)), ("forming", (4.0, 15.0))):
        emu = {}
        for name, extra in (("friction", {}), ("frictionless", _FRICTIONLESS)):
            _, d, _, _ = run({"pmac.tuning": t, "pmac.move_start_s": 1.0, "pmac.stop_after_s": 0.5, **extra}, runtime)
            emu[name] = float(np.max(np.abs(d["x_pos_mm"]))) * 1e3
        wv = 2.0 * math.pi * kpv
        a0 = wv * wv / 4.0
        tq = np.linspace(0.0, 0.5, 50_001)
        _, y = signal.impulse(signal.lti([1.0], [1.0, wv, a0 * (1.0 + kpp * t_d), a0 * kpp]), T=tq)
        out[t] = {"push_back_um": emu, "closed_form_um": 5.39 / j * float(np.max(np.abs(y))) * 6e-3 / (2 * math.pi) * 1e6}
    out["ratio"] = {"emulator": out["forming"]["push_back_um"]["frictionless"] / out["milling"]["push_back_um"]["frictionless"],
                    "closed_form": out["forming"]["closed_form_um"] / out["milling"]["closed_form_um"],
                    "k_pv_ratio_squared": (60.0 / 15.0) ** 2}
    return out


def closed_forms() -> dict[str, dict[str, float]]:
    """Peak positioning errors of ideal linear loops (no delays, friction, load, quantisation), µm,
    for the 240 mm/min velocity step (scipy.signal): the analysis of docs §5.

    * ``p_loop``: P position loop, ideal velocity loop: e = v/K_PP·(1 − e^(−K_PP·t)), over the 0.5 s move;
    * ``si_integral``: + K_IP = 64 1/s² (parallel): E(s) = v/(s² + K_PP·s + K_IP), peak;
    * ``ff_ip``: velocity feed-forward 1.0 into the I-P velocity loop H = (ω_v²/c)/(s² + ω_v·s + ω_v²/c),
      c = 4: E = (1 − H)/(s + K_PP·H)·V(s), peak over the move; ``ff_ip_no_kpp`` = c·v/ω_v (K_PP → 0).
    """
    from scipy import signal

    v = 4.0  # mm/s
    t = np.linspace(0.0, 3.0, 300_001)
    move = t <= 0.5
    out: dict[str, dict[str, float]] = {}
    for name, kpp, kpv in (("milling", 40.0, 60.0), ("forming", 4.0, 15.0)):
        wv, c = 2.0 * math.pi * kpv, 4.0
        a0 = wv * wv / c

        def peak(num: list[float], den: list[float], sel: np.ndarray) -> float:
            _, y = signal.step(signal.lti(num, den), T=t)
            return float(np.max(np.abs(v * y[sel]))) * 1e3

        out[name] = {"p_loop": peak([1.0], [1.0, kpp], move),
                     "si_integral": peak([1.0, 0.0], [1.0, kpp, 64.0], t >= 0),
                     "ff_ip": peak([1.0, wv, 0.0], [1.0, wv, a0, kpp * a0], move),
                     "ff_ip_no_kpp": c * v / wv * 1e3}
    out["ratio"] = {k: out["forming"][k] / out["milling"][k] for k in out["milling"]}
    return out


OSCILLATION_CORNERS_HZ = (50.0, 100.0, 200.0, 500.0, 1000.0)


def oscillation_corners(steps: dict[str, dict[str, Any]]) -> list[dict[str, float]]:
    """The velocity-oscillation numbers of the paper step runs for other high-pass corners."""
    rows = []
    for hz in OSCILLATION_CORNERS_HZ:
        m, f = (feed_drive_summary(steps[t]["c"], steps[t]["d"], steps[t]["summary"]["_params"], oscillation_hz=hz)
                for t in ("milling", "forming"))
        rows.append({"corner_hz": hz, "osc_milling": m["velocity_oscillation_mm_per_min"],
                     "osc_forming": f["velocity_oscillation_mm_per_min"],
                     "ratio": m["velocity_oscillation_mm_per_min"] / f["velocity_oscillation_mm_per_min"]})
    return rows


# -- plots (bridge/experiments/feed_drive.py draws them: the same figures `hilbridge run --report` makes) --
def write_figures(steps: dict[str, dict[str, Any]], vs: dict[str, dict[str, Any]], fs: dict[str, dict[str, Any]],
                  out: Path) -> None:
    """Fig. 7–10 of the paper from the step, velocity-step and failsafe runs."""
    step = [(LABEL[t], step_series(r["summary"]["_params"], r["c"], r["d"])) for t, r in steps.items()]
    failsafe = [(f"x reference, final load {name.replace('_', ' ')}", step_series(r["p"], r["c"], r["d"]))
                for name, r in fs.items()]
    plot_static_torque(out / "feed_drive_load.png", step[:1], "paper load, milling", failsafe=failsafe, t_max_s=0.6)
    plot_velocity_steps(out / "feed_drive_step_response.png",
                        [(LABEL[t], r["d"]["t_s"], r["d"]["x_vel_mm_per_min"]) for t, r in vs.items()],
                        240.0, 0.01)
    plot_positioning_error(out / "feed_drive_positioning_error.png", step, "2 mm at 240 mm/min, paper load")
    plot_velocity(out / "feed_drive_velocity.png", step, "2 mm at 240 mm/min, paper load", detail_s=(0.4, 0.42))


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items() if k not in ("c", "d", "p", "_params")}
    if isinstance(x, list):
        return [_jsonable(v) for v in x]
    if isinstance(x, float):
        return round(x, 6)
    return x


def main(argv: list[str] | None = None) -> int:
    global BAR
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runtime", choices=("bus-free", "node"), default="bus-free")
    ap.add_argument("--hemisphere", action="store_true", help="also run forming-hemisphere (~20 s)")
    ap.add_argument("--sensitivity", action="store_true", help="also run the sensitivity table (~40 s)")
    add_output_args(ap, "feed-drive")
    ap.add_argument("--json", type=Path, default=None, help="write the summaries here")
    args = ap.parse_args(argv)
    try:
        out = output_dir(args)
    except DocToolError as exc:
        print(f"feed_drive_report: error: {exc}", file=sys.stderr)
        return 2
    total = 6 + 2 * args.hemisphere + 2 * len(SENSITIVITY) * args.sensitivity
    BAR = tqdm(total=total, desc="feed-drive runs", unit="run", file=sys.stderr, disable=args.quiet)
    steps = step_runs(args.runtime)
    vs = velocity_steps(args.runtime)
    fs = failsafe_runs(args.runtime)
    write_figures(steps, vs, fs, out)
    m, f = steps["milling"]["summary"], steps["forming"]["summary"]
    result: dict[str, Any] = {
        "step": {t: r["summary"] for t, r in steps.items()},
        "ratio_positioning_error_forming_over_milling": f["max_following_error_um"] / m["max_following_error_um"],
        "ratio_oscillation_milling_over_forming":
            m["velocity_oscillation_mm_per_min"] / f["velocity_oscillation_mm_per_min"],
        "ratio_error_at_move_end": f["error_at_move_end_um"] / m["error_at_move_end_um"],
        "closed_forms_um": closed_forms(),
        "oscillation_corners": oscillation_corners(steps),
        "velocity_step": {t: r["summary"] for t, r in vs.items()},
        "failsafe": {k: r["summary"] for k, r in fs.items()},
    }
    if args.hemisphere:
        hemi = hemisphere_runs(args.runtime)
        plot_hemisphere(out / "feed_drive_hemisphere.png",
                        [(LABEL[t], hemisphere_series(r["c"], r["d"])) for t, r in hemi.items()], "hemisphere contours")
        result["hemisphere"] = {t: r["summary"] for t, r in hemi.items()}
    if args.sensitivity:
        result["sensitivity"] = sensitivity(args.runtime)
        result["load_at_rest"] = load_at_rest(args.runtime)
    BAR.close()
    text = json.dumps(_jsonable(result), indent=1)
    print(text)
    if args.json is not None:
        args.json.write_text(text)
    print(f"figures in {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
