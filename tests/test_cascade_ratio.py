"""What sets the milling/forming positioning-error ratio, and what sets the velocity oscillation.

Independent references: scipy.signal step responses of the ideal linear cascades (docs §5):
a P position loop around an ideal velocity loop lags v/K_PP·(1 − e^(−K_PP·t)); with velocity
feed-forward into the I-P velocity loop H = (ω_v²/c)/(s² + ω_v·s + ω_v²/c) the lag is
E = (1 − H)/(s + K_PP·H)·V, whose K_PP → 0 limit c·v/ω_v makes the ratio K_PV,m/K_PV,f = 4.
The emulator adds a 250 µs servo period, 100 µs link latency, the 80 µs current loop and the
1.5 ms acceleration ramps, which the closed forms leave out: hence the tolerances.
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
from firmware_sim.feed_drive import FeedDrive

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


def test_without_load_the_ratio_is_the_p_loops_k_pp_ratio() -> None:
    # as built, no load, no friction: ω* = K_PP·(e − T_d·ω), T_d = K_DP·T/128 (the PMAC derivative),
    # ω = H·ω*, H the I-P velocity loop (c = 4): E = V·(D + K_PP·T_d·a0)/(s·D + s·K_PP·T_d·a0 + K_PP·a0),
    # D = s² + ω_v·s + a0. The ideal-inner-loop value v/K_PP·(1 − e^(−K_PP·0.5 s)) is 100 / 865 µm:
    # the ratio is the K_PP ratio (10) less the forming lag's unfinished build-up
    err = {t: _summary({**CLEAN, "pmac.tuning": t, "pmac.stop_after_s": 0.55})["max_following_error_um"]
           for t in GAINS}
    for t, (kpp, kpv) in GAINS.items():
        wv = 2.0 * math.pi * kpv
        a0 = wv * wv / 4.0
        b = a0 * (1.0 + kpp * 500.0 * 250e-6 / 128.0)
        expected = _peak_um([1.0, wv, b], [1.0, wv, b, kpp * a0])  # 105.1 µm / 916.6 µm (emulator 103.8 / 914.9)
        assert err[t] == pytest.approx(expected, rel=0.02)
        assert err[t] > _peak_um([1.0], [1.0, kpp])  # the velocity loop only adds lag
    assert 8.0 < err["forming"] / err["milling"] < 10.0


def test_velocity_feed_forward_makes_the_ratio_the_k_pv_ratio() -> None:
    # what would have to be true for the paper's 4x: the velocity loop's lag sets the error
    err = {}
    for t, (kpp, kpv) in GAINS.items():
        err[t] = _summary({**CLEAN, "pmac.tuning": t, "pmac.velocity_ff": 1.0,
                           "pmac.stop_after_s": 0.55})["max_following_error_um"]
        wv = 2.0 * math.pi * kpv
        a0 = wv * wv / 4.0
        expected = _peak_um([1.0, wv, 0.0], [1.0, wv, a0, kpp * a0])  # 32.8 µm / 145.5 µm
        assert err[t] == pytest.approx(expected, rel=0.08)  # the loop delays cost milling 5 %
    assert 3.0 < err["forming"] / err["milling"] < 5.0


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
