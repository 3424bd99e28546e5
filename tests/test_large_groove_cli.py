"""§5.7 large grooves from the user's side: ``hilbridge run large-groove --tool …``, summary, report, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bridge.cli.main import main
from bridge.experiments.registry import experiment_rig
from bridge.experiments.run import run_experiment
from bridge.transports.busmap import Transport
from firmware_sim.base import ParamError


def test_cli_run_gives_the_summary_and_the_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["run", "large-groove", "--tool", "0.8mm", "--compensation", "deflection", "--transport", "virtual",
               "--duration", "0.5", "--seed", "1", "--quiet", "--report", str(tmp_path / "rep"),
               "--summary", str(tmp_path / "s.json")])
    assert rc == 0
    s = json.loads((tmp_path / "s.json").read_text())
    for key in ("max_radius_error_um", "rms_radius_error_um", "profile_sha256", "tool", "compensation",
                "max_radius_error_central_um", "stock_max_radius_error_um"):
        assert key in s
    assert (s["tool"], s["compensation"], s["tool_instance"]) == ("0.8mm", "deflection", 1)
    assert len(s["profile_sha256"]) == 64
    assert (tmp_path / "rep" / "section_error.png").stat().st_size > 1000
    assert (tmp_path / "rep" / "normal_force.png").exists()
    assert "max_radius_error_um" in (tmp_path / "rep" / "report.md").read_text()


def test_same_seed_same_profile_and_seed_moves_it() -> None:
    def sha(seed: int) -> str:
        s = run_experiment("large-groove", tool="0.8mm", compensation="deflection", transport=Transport.VIRTUAL,
                           duration_s=0.6, seed=seed).summary
        return str(s["profile_sha256"])

    first = sha(4)
    assert sha(4) == first  # deterministic: seeded noise, virtual time
    assert sha(5) != first  # the load-cell noise (and so the compensation) follows the seed


def test_cli_refuses_an_unknown_tool_with_the_choices(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["run", "large-groove", "--tool", "2.0mm", "--transport", "virtual", "--quiet"])
    assert rc == 2
    assert "--tool '2.0mm' is not a large-groove tool: use one of 3.0mm, 0.8mm" in capsys.readouterr().err


def test_unknown_tool_and_unsupported_options_are_refused_clearly() -> None:
    with pytest.raises(ParamError, match=r"--tool '2\.0mm'.*3\.0mm, 0\.8mm"):
        experiment_rig("large-groove", tool="2.0mm")
    with pytest.raises(ParamError, match="large-groove supports --compensation none or deflection"):
        experiment_rig("large-groove", tool="0.8mm", compensation="depth")
    with pytest.raises(ParamError, match="--tool applies to large-groove, not linear-groove; linear-groove takes --compensation"):
        experiment_rig("linear-groove", tool="0.8mm")
    with pytest.raises(ParamError, match=r"machine\.tool_instance"):
        experiment_rig("large-groove", tool="0.8mm", values={"machine.tool_instance": 3})


def test_tool_selects_program_force_range_and_daq_model() -> None:
    rough = experiment_rig("large-groove", tool="3.0mm").params
    finish = experiment_rig("large-groove", tool="0.8mm").params
    assert (rough["pmac.program"], finish["pmac.program"]) == ("large-groove-rough", "large-groove-finish")
    assert (rough["daq.normal_channel"], finish["daq.normal_channel"]) == ("fz", "yz")
    assert finish["daq.model.radial_stiffness_n_per_m"] == pytest.approx(98_930.0)
    # the 3.0 mm tool's model: Table 1 scaled as a cantilever at L/D = 5 (k_r ∝ D⁴/L³ = ×3.75)
    assert rough["daq.model.radial_stiffness_n_per_m"] == pytest.approx(98_930.0 * 3.75, rel=1e-12)
    assert rough.f("pmac.force_n_per_volt") == pytest.approx(1.0 / rough.f("harness.force_volts_per_n"))
