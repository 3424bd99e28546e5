"""§5.7 large grooves over the virtual bus: the finish sweep, compensated and not."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from bridge.experiments.large_groove import section_error
from bridge.experiments.large_groove_figures import run_large_groove

#: stop the finish program at 1.25 s: the sweep (from 0.36 s, 80°/s) has reached γ ≈ +8°
STOP_S = 1.25
WINDOW_DEG = (-35.0, 0.0)


@pytest.fixture(scope="module")
def finish_runs() -> dict[str, tuple[dict[str, Any], Any]]:
    return {c: run_large_groove("0.8mm", c, values={"pmac.stop_after_s": STOP_S}, seed=2)
            for c in ("none", "deflection")}


def _window_error(m: Any) -> np.ndarray:
    g, e = section_error(m, "0.8mm")
    sel = (g >= math.radians(WINDOW_DEG[0])) & (g <= math.radians(WINDOW_DEG[1]))
    return e[sel]


def test_uncompensated_error_is_the_deflection_growing_up_the_wall(finish_runs: Any) -> None:
    _, m = finish_runs["none"]
    e = _window_error(m)
    # material left everywhere (the tool deflects away), tens of µm, larger at −35° than at 0°
    # because the normal stiffness falls as the normal turns away from the tool axis
    assert np.all(e > 10.0)
    assert e[0] > 1.3 * e[-1]


def test_deflection_compensation_reduces_the_error_and_overcuts(finish_runs: Any) -> None:
    e_none = np.abs(_window_error(finish_runs["none"][1])).max()
    e = _window_error(finish_runs["deflection"][1])
    # the section is the envelope of every pass, so the flute that deflects least (~30 µm against
    # the captured peak's ~45 µm) leaves the surface: compensating the captured maximum overcuts.
    # This machine's compliance acts along the normal only (no feed-force coupling, which in the
    # small-groove machine lifts that flute's tip by about as much), so the overcut stays.
    assert np.abs(e).max() < 0.7 * e_none
    assert np.median(e) < 0.0


def test_force_on_the_tool_follows_the_local_normal(finish_runs: Any) -> None:
    _, m = finish_runs["none"]
    f, g, t = m["force_true_n"], m["gamma_rad"], m["process_t_s"]
    # per spindle revolution (6 ms): the |F|²-weighted mean direction of (F_y, F_z), the
    # direction of the thrust-dominated peaks (the estimate the DAQ's 'yz' mode uses)
    rev = np.floor(t / 6e-3).astype(int)
    w = f[:, 1] ** 2 + f[:, 2] ** 2
    cutting = np.bincount(rev, w) > 0.5 * np.bincount(rev, w).max()
    fy = np.bincount(rev, w * f[:, 1])[cutting]
    fz = np.bincount(rev, w * f[:, 2])[cutting]
    gamma = (np.bincount(rev, g) / np.bincount(rev))[cutting]
    direction = np.arctan2(-fy, fz)  # force on the tool along −m(γ) = (−sin γ, cos γ)
    assert np.ptp(np.degrees(gamma)) > 30.0  # the normal really did turn
    # within a few degrees of the normal: the cutting force along the feed tilts it a little
    # (measured 2° at the bottom to 6° at −35°, docs/large-grooves.md)
    assert np.degrees(np.abs(direction - gamma)).max() < 7.0
    slope = np.polyfit(gamma, direction, 1)[0]
    assert slope == pytest.approx(1.0, abs=0.1)
