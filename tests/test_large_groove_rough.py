"""§5.7 rough pass over the virtual bus: the section it cuts is the finish pass's stock (Fig. 55)."""

from __future__ import annotations

import numpy as np
import pytest

from bridge.experiments.large_groove import section_error
from bridge.experiments.large_groove_figures import run_large_groove
from bridge.experiments.registry import experiment_rig


def test_rough_pass_section_matches_the_quasi_static_stock_of_the_finish_pass() -> None:
    s, m = run_large_groove("3.0mm", "none", seed=1)
    g, e = section_error(m, "3.0mm")
    # the 3.0 mm ball deflects ~20–31 µm at the bottom (the two flutes' ≈ 35 / 54 N on k_n ≈ 1.7 MN/m);
    # the surface is the envelope of every pass, so the flute that deflects least leaves the bottom
    # (within its ±0.6 µm runout reach): material is left everywhere, less up the sides, where the
    # rigid-body lift projects as δ·cos γ
    late = m["pass_t_s"] > 0.5 * m["pass_t_s"][-1]
    flute_defl = [float(np.median(m["pass_deflection_um"][late & (m["pass_flute"] == j)])) for j in (0, 1)]
    assert s["max_deflection_um"] > max(flute_defl) - 1.0
    assert min(flute_defl) == pytest.approx(float(e[np.argmin(np.abs(g))]), abs=1.5)
    assert np.all(e > 0.5 * e.max())
    assert e[np.argmin(np.abs(g))] > e[0]
    # the finish machine builds its stock from the same model without servo dynamics: the two
    # sections agree to the slides' following error and the seeded load-cell noise (< 0.5 µm)
    finish = experiment_rig("large-groove", tool="0.8mm", seed=1).make_device("machine")
    stock = finish.logs()["section_before_um"]
    sel = np.abs(m["section_gamma_rad"]) <= np.radians(s["gamma_limit_deg"])
    assert m["section_radius_um"][sel] == pytest.approx(stock[sel], abs=0.5)
