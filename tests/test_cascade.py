"""The cascade controller against the feed drive (firmware_sim.cascade), bus-free and on the runtime.

Independent references: eq. 12–13 by hand; the critically damped I-P velocity loop's closed
form (rise time 3.36/a, a = π·K_PV); the P position loop's ramp lag v·(1/K_PP + K_DP·T/128);
the failsafe timing from the status rate and the link latency; and bridge.runtime.node's runtime,
which must give bit-identical logs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import pytest

from bridge.analysis.feed_drive import feed_drive_summary, profile_hash_input, velocity_step_summary
from firmware_sim.base import ParamError, ParamValue
from firmware_sim.cascade import (
    CascadeController,
    CascadeGains,
    Tuning,
    rig_params,
    run_bus_free,
    t_iv_s,
)
from firmware_sim.feed_drive import FeedDrive
from protocols.feed_drive_wires import feed_drive_harness

H = feed_drive_harness()
LOAD_TRIP = math.nextafter(6.66, 7.0)


def _run(values: Mapping[str, ParamValue], t_end_s: float = 10.0) -> tuple[dict[str, Any], CascadeController, FeedDrive]:
    p = rig_params(values)
    c, d = CascadeController(p, H), FeedDrive(p, H)
    run_bus_free(H, [c, d], round(t_end_s * 1e9))
    return {"params": p, "c": c.logs(), "d": d.logs()}, c, d


@pytest.fixture(scope="module")
def paper_runs() -> dict[str, dict[str, Any]]:
    out = {}
    for t in ("milling", "forming"):
        r, _, _ = _run({"pmac.tuning": t})
        r["summary"] = feed_drive_summary(r["c"], r["d"], r["params"])
        out[t] = r
    return out


def _vstep(tuning: str, b: float = 0.0) -> dict[str, Any]:
    # frictionless, unloaded: the linear loop whose closed forms the tests use
    vals: dict[str, ParamValue] = {"pmac.tuning": tuning, "pmac.program": "velocity-step", "pmac.move_start_s": 0.01,
            "pmac.settle_s": 0.3, "pmac.velocity_setpoint_weight": b, "feed_drive.load_profile": "none",
            "feed_drive.friction_coefficient": 0.0, "feed_drive.preload_torque_nm": 0.0}
    r, _, _ = _run(vals)
    return velocity_step_summary(r["c"], r["d"], r["params"])


def test_eq12_eq13_integral_gains_by_hand() -> None:
    # T_IV = 4/(2π·15) = 0.0424413 s, K_IV = 15/T_IV = 353.429 Hz/s; milling 0.0106103 s, 5654.87 Hz/s
    assert t_iv_s(15.0) == pytest.approx(0.0424413, rel=1e-6)
    g_f = CascadeGains.from_params(rig_params({"pmac.tuning": "forming"}))
    g_m = CascadeGains.from_params(rig_params({"pmac.tuning": "milling"}))
    assert (g_f.k_pp, g_f.k_pv, g_f.k_iv) == (4.0, 15.0, pytest.approx(353.429, rel=1e-5))
    assert (g_m.k_pp, g_m.k_pv, g_m.k_iv) == (40.0, 60.0, pytest.approx(5654.87, rel=1e-5))
    assert g_m.t_iv_s == pytest.approx(0.0106103, rel=1e-5)
    g_yaskawa = CascadeGains.from_params(rig_params({"pmac.tuning": "milling", "pmac.t_iv_s": 0.02}))
    assert g_yaskawa.k_iv == pytest.approx(3000.0, rel=1e-12)
    custom = CascadeGains.from_params(rig_params({"pmac.tuning": "custom", "pmac.k_pv": 30.0, "pmac.k_iv": 100.0}))
    assert (custom.k_pv, custom.k_iv) == (30.0, 100.0)
    with pytest.raises(ParamError, match=r"pmac\.tuning"):
        rig_params({"pmac.tuning": "aspif"})


@pytest.mark.parametrize("tuning", ["milling", "forming"])
def test_velocity_loop_is_critically_damped_at_k_pv_hz(tuning: str) -> None:
    # I-P with T_IV = 4/(2π K_PV): ω/ω* = a²/(s + a)², a = π·K_PV; 10–90 % rise time = 3.3577/a
    k_pv = {"milling": 60.0, "forming": 15.0}[tuning]
    s = _vstep(tuning)
    assert s["rise_time_s"] == pytest.approx(3.3577 / (math.pi * k_pv), rel=0.05)
    assert s["overshoot_pct"] < 1.0  # delays and quantisation only (a critically damped loop has none)
    assert abs(s["steady_state_error_pct"]) < 0.1


def test_a_pi_velocity_loop_must_overshoot() -> None:
    # PI on an integrator is type 2: the error integral of a step is zero, so it overshoots (13.5 % at c = 4)
    assert _vstep("forming", b=1.0)["overshoot_pct"] == pytest.approx(13.5, abs=2.0)


def test_milling_ramp_lag_is_v_over_kpp_plus_the_pmac_derivative_term() -> None:
    r, _, _ = _run({"pmac.tuning": "milling", "feed_drive.load_profile": "none", "pmac.stop_after_s": 0.5})
    t = r["c"]["t_s"]
    n = len(t)
    err_um = (r["c"]["x_ref_mm"] - r["d"]["x_pos_mm"][:n]) * 1e3
    late = (t > 0.3) & (t < 0.49)
    expected = 4.0 * (1 / 40.0 + 500.0 * 250e-6 / 128.0) * 1e3  # 103.9 µm
    assert np.mean(err_um[late]) == pytest.approx(expected, rel=0.02)


def test_paper_findings_qualitatively(paper_runs: dict[str, dict[str, Any]]) -> None:
    m, f = paper_runs["milling"]["summary"], paper_runs["forming"]["summary"]
    # milling tuning: smaller positioning error, larger velocity oscillation (Fig. 9, Fig. 10); how much
    # smaller is its mechanism's (the K_PP-ratio lag plus the load's push-back): test_cascade_ratio.py
    assert f["max_following_error_um"] > m["max_following_error_um"]
    assert m["velocity_oscillation_mm_per_min"] > 2 * f["velocity_oscillation_mm_per_min"]
    # no overshoot beyond a few encoder counts (0.73 µm) and settled, with either tuning
    assert m["overshoot_um"] < 5.0 and f["overshoot_um"] < 0.01 * f["max_following_error_um"]
    assert abs(m["steady_state_error_um"]) < 1.0 and abs(f["steady_state_error_um"]) < 10.0
    # the paper's load case (exactly 6.66 N·m) runs to the end
    for s in (m, f):
        assert not s["stopped_by_failsafe"] and s["max_static_torque_nm"] == 6.66
        assert s["end_t_s"] == pytest.approx(2.0 / 4.0 + 4.0 / 2680.0 + 2.0, abs=250e-6)  # move + settle


def test_failsafe_halts_every_axis_one_status_sample_plus_latency_later() -> None:
    vals: dict[str, ParamValue] = {"pmac.tuning": "milling", "feed_drive.paper_load_final_nm": LOAD_TRIP}
    r, c, _ = _run(vals)
    s = feed_drive_summary(r["c"], r["d"], r["params"])
    assert s["stopped_by_failsafe"] and s["fault_t_s"] == pytest.approx(0.2)
    # the 0.2 s status sample reaches the controller at 0.2001 s: its next servo tick is 0.20025 s
    assert s["halt_t_s"] == pytest.approx(0.20025, abs=1e-9)
    t = r["c"]["t_s"]
    after = t >= s["halt_t_s"]
    for a in "xyz":
        ref = r["c"][f"{a}_ref_mm"][after]
        assert np.all(ref == ref[0])
    assert c.state.value == "fault" and t[-1] == pytest.approx(0.25025, abs=1e-9)
    assert c.faults and c.faults[0][0] == 200_100_000  # the fault frame, stamp + latency, recorded
    # deterministic: the same run twice gives the same profile hash
    r2, _, _ = _run(vals)
    assert feed_drive_summary(r2["c"], r2["d"], r2["params"])["profile_sha256"] == s["profile_sha256"]


def test_node_runtime_gives_the_same_numbers_as_the_bus_free_runner() -> None:
    from bridge.rig.config import make_rig
    from bridge.rig.orchestrate import run_rig
    from bridge.rig.specs import RigSpec
    from bridge.transports.busmap import Transport

    vals: dict[str, ParamValue] = {"pmac.tuning": "forming", "feed_drive.paper_load_final_nm": LOAD_TRIP}
    spec = RigSpec("feed-drive-test", {"pmac": "firmware_sim.cascade:CascadeController",
                                       "feed_drive": "firmware_sim.feed_drive:FeedDrive"},
                   lambda p: feed_drive_harness())
    out = run_rig(make_rig(spec, values=vals), Transport.VIRTUAL)
    ref, _, _ = _run(vals)
    for key, arr in ref["c"].items():
        np.testing.assert_array_equal(out.logs["pmac"][key], arr, err_msg=key)
    assert (feed_drive_summary(out.logs["pmac"], out.logs["feed_drive"], ref["params"])["profile_sha256"]
            == feed_drive_summary(ref["c"], ref["d"], ref["params"])["profile_sha256"])
    n = len(ref["d"]["t_s"])
    for key, arr in ref["d"].items():
        np.testing.assert_array_equal(out.logs["feed_drive"][key][:n] if key != "fault_t_s"
                                      else out.logs["feed_drive"][key], arr, err_msg=key)



def test_summary_on_synthetic_logs() -> None:
    t = np.arange(0, 1.0, 250e-6)
    moving = t < 0.5
    ref = np.where(moving, t * 4.0, 2.0)
    phase = np.where(moving, 3.0, 4.0)  # DECEL, DONE …
    phase[(t >= 0.05) & (t < 0.45)] = 2.0  # … CRUISE
    x = np.where(moving, ref - 0.1, 2.0 + 0.003 * np.exp(-(t - 0.5) / 0.01))  # 100 µm lag, 3 µm overshoot
    amp = 6.0  # mm/min of 1 kHz ripple on the velocity
    v = np.where(moving, 240.0 + amp * np.sin(2 * np.pi * 1000.0 * t), 0.0)
    zeros = np.zeros_like(t)
    c = {"t_s": t, "x_ref_mm": ref, "x_ref_vel_mm_per_min": np.where(moving, 240.0, 0.0), "phase": phase,
         "halt_t_s": np.array([]), **{f"{a}_torque_cmd_nm": zeros for a in "xyz"}}
    d = {"t_s": t, "x_pos_mm": x, "x_vel_mm_per_min": v, "x_static_torque_nm": zeros + 1.0,
         "fault_t_s": np.array([]), **{f"{a}_pos_mm": zeros for a in "yz"}}
    s = feed_drive_summary(c, d, {"pmac.move_axis": "x", "pmac.move_mm": 2.0, "pmac.tuning": "milling"})
    assert s["max_following_error_um"] == pytest.approx(100.0, rel=1e-9)
    assert s["overshoot_um"] == pytest.approx(3.0, rel=1e-9)
    assert s["error_at_move_end_um"] == pytest.approx(-3.0, rel=1e-9)  # first DONE sample: x = 2.003 mm
    assert s["steady_state_error_um"] == pytest.approx(0.0, abs=1e-6)
    # RMS of a sine is amp/√2; the 200 Hz 2nd-order high-pass, run both ways, passes 1 kHz at
    # 1/(1 + 0.2⁴) = 0.9984
    assert s["velocity_oscillation_mm_per_min"] == pytest.approx(amp / math.sqrt(2) / (1 + 0.2**4), rel=2e-3)
    assert s["velocity_ripple_mm_per_min"] == pytest.approx(amp / math.sqrt(2), rel=2e-3)
    assert not s["stopped_by_failsafe"] and len(profile_hash_input(c, d)) == 7
    with pytest.raises(ValueError, match="share fewer"):
        feed_drive_summary({**c, "t_s": t + 0.1234567}, d, {})


def test_tunings_enum_covers_the_paper() -> None:
    assert {t.value for t in Tuning} == {"milling", "forming", "custom"}


def test_harness_must_match_the_servo_rate() -> None:
    from firmware_sim.cascade import feed_drive_harness_from_params
    from protocols.errors import HarnessError

    p = rig_params({"pmac.servo_hz": 2000.0})
    assert feed_drive_harness_from_params(p).wire("drive_encoder").rate_hz == 2000.0
    CascadeController(p, feed_drive_harness_from_params(p))
    with pytest.raises(HarnessError, match="servo_hz"):
        CascadeController(p, H)


def test_hemisphere_contour_numbers() -> None:
    from bridge.analysis.feed_drive import hemisphere_summary
    from bridge.experiments.feed_drive import PRESETS

    small = {**PRESETS["forming-hemisphere"], "pmac.hemisphere_radius_mm": 0.6,
             "pmac.hemisphere_z_step_mm": 0.1, "pmac.hemisphere_contours": 1, "pmac.feed_mm_per_min": 600.0,
             "pmac.settle_s": 0.05}
    s = {}
    for t in ("milling", "forming"):
        r, _, _ = _run({**small, "pmac.tuning": t})
        s[t] = hemisphere_summary(r["c"], r["d"], r["params"])
    assert [c["move"] for c in s["milling"]["circles"]] == [2]
    assert s["milling"]["mean_speed_oscillation_mm_per_min"] > 2 * s["forming"]["mean_speed_oscillation_mm_per_min"]
    assert s["forming"]["mean_radial_error_rms_um"] > 5 * s["milling"]["mean_radial_error_rms_um"]
    assert not s["milling"]["stopped_by_failsafe"]
