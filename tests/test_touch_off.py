"""Touch-off and the predicted-depth start transient (§5.2.2, §5.4): the rig, over the bus."""

from __future__ import annotations

import numpy as np
import pytest

from bridge.experiments.registry import experiment_rig
from bridge.rig.orchestrate import run_rig
from bridge.transports.busmap import Transport


def _run(values: dict[str, object], duration_s: float, compensation: str = "none"):  # type: ignore[no-untyped-def]
    rig = experiment_rig("linear-groove", compensation=compensation, values=values, duration_s=duration_s)
    return run_rig(rig, Transport.DIRECT)


def test_a_feed_far_below_rounding_still_touches() -> None:
    # a holding x axis creeps at ~1e-36 m/s: the top flute must still rub (chip ~0), not float away
    m = experiment_rig("linear-groove").make_device("machine")
    for v in (0.0, 1e-36, -1e-30):
        chips = m._chips(v)
        assert max(chips) >= 0.0 and max(chips) < 1e-6, (v, chips)


def test_touch_off_finds_the_surface() -> None:
    out = _run({"pmac.program": "touch-off"}, 1.6)
    notes = [text for _, text in out.stats["pmac"]["notes"]]
    found = [t for t in notes if "touch-off found the surface" in t]
    assert found, notes
    z_um = float(found[0].split("z = ")[1].split()[0])
    # the seeded form is ~0 at the start point and the flutes' runout reaches a few µm below the tip
    assert -5.0 < z_um < 5.0


def _retreat_um(out) -> float:  # type: ignore[no-untyped-def]
    p = out.logs["pmac"]
    t, z = p["loop_t_s"], p["z_encoder_m"] * 1e6
    ing = p["in_groove"] > 0.5
    t0 = float(t[ing][0])
    early = (t >= t0) & (t < t0 + 1.0)
    return float(np.max(z[early]) - z[early][0])


@pytest.mark.parametrize("comp", ["depth"])
def test_depth_law_backs_away_more_from_a_harder_start_contact(comp: str) -> None:
    base = {"pmac.program": "touch-off-groove", "pmac.daq_filter_enabled": False}
    soft = _run({**base, "pmac.touch_off_threshold_n": 0.1}, 2.6, comp)
    hard = _run({**base, "pmac.touch_off_threshold_n": 2.0}, 2.6, comp)
    # eq. 5 at zero desired depth with a contact force: ε = 0 − x̂(F) < 0, the tool rises
    assert _retreat_um(hard) > 5.0
    assert _retreat_um(hard) > 10 * max(_retreat_um(soft), 0.05)


def test_a_program_without_a_groove_still_gets_a_summary(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from bridge.experiments.run import run_experiment

    s = run_experiment("linear-groove", transport=Transport.DIRECT, settings={"pmac.program": "touch-off"},
                       duration_s=1.6, report_dir=tmp_path / "rep").summary
    assert "no groove" in s["note"]
    assert any("touch-off found the surface" in e for e in s["events"])
    # the report says so, with the run's settings, and draws no profile
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "the program cut no groove" in md and "`pmac.program` | `touch-off` | `--set`" in md
    assert not list((tmp_path / "rep").glob("*.png"))
