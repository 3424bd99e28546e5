"""What sets the milling/forming positioning-error ratio, and what sets the velocity oscillation.

Independent references: scipy.signal responses of the ideal linear cascades (docs §5):
a P position loop around an ideal velocity loop lags v/K_PP·(1 − e^(−K_PP·t)) (the ratio is
the K_PP ratio, less the forming lag's unfinished build-up); with velocity feed-forward into
the I-P velocity loop H = (ω_v²/c)/(s² + ω_v·s + ω_v²/c) the lag is E = (1 − H)/(s + K_PP·H)·V,
whose K_PP → 0 limit c·v/ω_v makes the ratio the K_PV ratio (4); a load-torque step d on a loop
at rest pushes the slide back by d times the impulse response of
1/(s³ + ω_v·s² + a0·(1 + K_PP·T_d)·s + a0·K_PP), a0 = ω_v²/c, ≈ c·d/ω_v² (a ratio near the K_PV
ratio squared). The emulator adds a 250 µs servo period, 100 µs link latency, the 80 µs
current loop and the 1.5 ms acceleration ramps, which the closed forms leave out: hence the
tolerances. Each test compares the emulator's ratio with its mechanism's, not with a window.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import pytest
from scipy import signal

from bridge.analysis.feed_drive import feed_drive_summary
from firmware_sim.base import ParamValue
from firmware_sim.cascade import (
    CascadeController,
    feed_drive_harness_from_params,
    rig_params,
    run_bus_free,
)
from firmware_sim.feed_drive import MASS_KG, FeedDrive, axis_inertia_kg_m2

V_MM_PER_S = 4.0  # 240 mm/min
GAINS = {"milling": (40.0, 60.0), "forming": (4.0, 15.0)}  # K_PP 1/s, K_PV Hz
CLEAN: dict[str, ParamValue] = {"feed_drive.load_profile": "none", "feed_drive.friction_coefficient": 0.0,
                                "feed_drive.preload_torque_nm": 0.0}


def _summary(values: Mapping[str, ParamValue]) -> dict[str, Any]:
    p = rig_params(values)
    h = feed_drive_harness_from_params(p)
    c, d = CascadeController(p, h), FeedDrive(p, h)
    run_bus_free(h, [c, d], 1 << 62)
    return feed_drive_summary(c.logs(), d.logs(), p)


def _peak_um(num: list[float], den: list[float], t_max_s: float = 0.5) -> float:
    t = np.linspace(0.0, t_max_s, 50_001)
    _, y = signal.step(signal.lti(num, den), T=t)
    return float(np.max(np.abs(y))) * V_MM_PER_S * 1e3


T_D_S = 500.0 * 250e-6 / 128.0  # the PMAC position derivative K_DP·T/128 as a time (0.98 ms)


def _lag_closed_form_um(kpp: float, kpv: float) -> float:
    """Peak lag over the 0.5 s move of the P (+ PMAC derivative) loop around the I-P loop (c = 4).

    ω* = K_PP·(e − T_d·ω), ω = H·ω*: E = V·(D + K_PP·T_d·a0)/(s·D + s·K_PP·T_d·a0 + K_PP·a0),
    D = s² + ω_v·s + a0.
    """
    wv = 2.0 * math.pi * kpv
    a0 = wv * wv / 4.0
    b = a0 * (1.0 + kpp * T_D_S)
    return _peak_um([1.0, wv, b], [1.0, wv, b, kpp * a0])


def test_without_load_the_ratio_is_the_p_loops_k_pp_ratio() -> None:
    # as built, no load, no friction
    err = {t: _summary({**CLEAN, "pmac.tuning": t, "pmac.stop_after_s": 0.55})["max_following_error_um"]
           for t in GAINS}
    closed = {t: _lag_closed_form_um(kpp, kpv) for t, (kpp, kpv) in GAINS.items()}  # 105.1 / 916.6 µm
    for t, (kpp, _) in GAINS.items():
        assert err[t] == pytest.approx(closed[t], rel=0.02)  # emulator 103.8 / 914.9 µm
        assert err[t] > _peak_um([1.0], [1.0, kpp])  # the velocity loop only adds lag
    assert err["forming"] / err["milling"] == pytest.approx(closed["forming"] / closed["milling"], rel=0.03)
    # and that is the K_PP ratio, less the forming lag's unfinished build-up over the 0.5 s move
    (kpp_m, _), (kpp_f, _) = GAINS["milling"], GAINS["forming"]
    assert closed["forming"] / closed["milling"] == pytest.approx(
        kpp_m / kpp_f * (1 - math.exp(-kpp_f * 0.5)) / (1 - math.exp(-kpp_m * 0.5)), rel=0.02)


def test_velocity_feed_forward_makes_the_ratio_the_k_pv_ratio() -> None:
    # what would have to be true for the paper's 4x: the velocity loop's lag sets the error
    err, closed = {}, {}
    for t, (kpp, kpv) in GAINS.items():
        err[t] = _summary({**CLEAN, "pmac.tuning": t, "pmac.velocity_ff": 1.0,
                           "pmac.stop_after_s": 0.55})["max_following_error_um"]
        wv = 2.0 * math.pi * kpv
        a0 = wv * wv / 4.0
        closed[t] = _peak_um([1.0, wv, 0.0], [1.0, wv, a0, kpp * a0])  # 32.8 µm / 145.5 µm
        assert err[t] == pytest.approx(closed[t], rel=0.08)  # the loop delays cost milling 5 %
    assert err["forming"] / err["milling"] == pytest.approx(closed["forming"] / closed["milling"], rel=0.08)
    # which the P position loop trims from the K_PP → 0 limit c·v/ω_v: the K_PV ratio, for any c
    kpv_m, kpv_f = GAINS["milling"][1], GAINS["forming"][1]
    assert closed["forming"] / closed["milling"] == pytest.approx(kpv_m / kpv_f, rel=0.15)


def test_a_load_step_at_rest_pushes_back_by_the_velocity_loops_disturbance_response() -> None:
    # the paper's 5.39 N·m from t = 0 on a loop at rest (no move in the run): the slide is pushed back
    # by about c·d/ω_v² (d = M/J), then K_PP returns it; forming/milling ≈ (K_PV ratio)² = 16 (18 with K_PP)
    j = axis_inertia_kg_m2("x", MASS_KG["x"])
    push, closed = {}, {}
    for t, (kpp, kpv) in GAINS.items():
        p = rig_params({**CLEAN, "feed_drive.load_profile": "paper", "pmac.tuning": t, "pmac.move_start_s": 1.0,
                        "pmac.stop_after_s": 0.5})
        h = feed_drive_harness_from_params(p)
        c, d = CascadeController(p, h), FeedDrive(p, h)
        run_bus_free(h, [c, d], 1 << 62)
        push[t] = float(np.max(np.abs(d.logs()["x_pos_mm"]))) * 1e3
        wv = 2.0 * math.pi * kpv
        a0 = wv * wv / 4.0
        tq = np.linspace(0.0, 0.5, 50_001)
        _, y = signal.impulse(signal.lti([1.0], [1.0, wv, a0 * (1.0 + kpp * T_D_S), a0 * kpp]), T=tq)
        closed[t] = 5.39 / j * float(np.max(np.abs(y))) * 6e-3 / (2 * math.pi) * 1e6  # µm of slide
        assert push[t] == pytest.approx(closed[t], rel=0.05)  # 55 / 1020 µm
    assert push["forming"] / push["milling"] == pytest.approx(closed["forming"] / closed["milling"], rel=0.05)
    kpv_m, kpv_f = GAINS["milling"][1], GAINS["forming"][1]
    assert 1.0 < closed["forming"] / closed["milling"] / (kpv_m / kpv_f) ** 2 < 1.25


def test_a_settled_load_leaves_the_ratio_of_the_unloaded_loops() -> None:
    # a load present long before the move (the forming loop's push-back decays with 1/K_PP = 0.25 s:
    # 2 s is 8 time constants) and held through it is a constant torque the velocity integrator
    # already holds: by superposition the move's error is the unloaded one; with velocity
    # feed-forward that is the K_PV-ratio reading. (The PMAC's at-rest position integral would
    # remember the settling's push-back; K_IP = 0 keeps the loops linear.)
    for ff in (0.0, 1.0):
        err, err0 = {}, {}
        for t, (kpp, kpv) in GAINS.items():
            base: dict[str, ParamValue] = {
                "feed_drive.friction_coefficient": 0.0, "feed_drive.preload_torque_nm": 0.0, "pmac.tuning": "custom",
                "pmac.k_pp": kpp, "pmac.k_pv": kpv, "pmac.k_ip": 0.0, "pmac.velocity_ff": ff}
            err[t] = _summary({**base, "pmac.move_start_s": 2.0, "feed_drive.paper_load_step_s": 0.0,
                               "pmac.stop_after_s": 2.55})["max_following_error_um"]
            err0[t] = _summary({**base, "feed_drive.load_profile": "none", "pmac.stop_after_s": 0.55})[
                "max_following_error_um"]
            assert err[t] == pytest.approx(err0[t], rel=0.01)
        assert err["forming"] / err["milling"] == pytest.approx(err0["forming"] / err0["milling"], rel=0.02)


def test_velocity_oscillation_is_encoder_quantisation_amplified_by_k_pv() -> None:
    # the velocity is a difference of 8192-count readings: the chatter grows with K_PV ...
    osc = [_summary({"pmac.tuning": "custom", "pmac.k_pv": k, "pmac.stop_after_s": 0.45})
           ["velocity_oscillation_mm_per_min"] for k in (30.0, 60.0, 120.0)]
    assert osc[0] < osc[1] < osc[2]
    assert osc[2] / osc[0] == pytest.approx(4.0, rel=0.3)  # roughly ∝ K_PV (1.55, 2.74, 5.81 mm/min)
    # ... and falls with a 16x finer encoder (what is left: torque-DAC steps, friction)
    fine = _summary({"pmac.tuning": "milling", "feed_drive.encoder_counts_per_rev": 1 << 17,
                     "pmac.stop_after_s": 0.45})["velocity_oscillation_mm_per_min"]
    assert fine < osc[1] / 3.0
