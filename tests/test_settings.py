"""Settings: conflicts refused by name, nearest-match suggestions, `params --all`, `config` round trip,
examples/rig.toml, and the Python API's import cost and argument forms."""

from __future__ import annotations

import argparse
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from bridge.cli.config import register
from bridge.cli.main import main
from bridge.experiments.contract import Compensation, Options, Tuning
from bridge.experiments.registry import EXPERIMENTS, RigSettings, build_rig, experiment_rig
from bridge.rig.config import parse_sets
from firmware_sim.base import ParamError

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(("argv", "message"), [
    (["linear-groove", "--set", "pmac.compensation=deflection", "--compensation", "none"],
     "--compensation none and --set pmac.compensation=deflection disagree: give one of them"),
    (["feed-drive-step", "--tuning", "forming", "--set", "pmac.tuning=milling"],
     "--tuning forming and --set pmac.tuning=milling disagree"),
    (["large-groove", "--tool", "0.8mm", "--set", "large_groove.tool=3.0mm"],
     "--tool 0.8mm and --set large_groove.tool=3.0mm disagree"),
    (["linear-groove", "--seed", "3", "--set", "run.seed=4"], "--seed 3 and --set run.seed=4 disagree"),
    (["linear-groove", "--duration", "2", "--set", "pmac.stop_after_s=3"], "--duration 2.0 and --set pmac.stop_after_s=3"),
    (["linear-groove", "--tuning", "forming"],
     "--tuning applies to feed-drive-step, forming-hemisphere, not linear-groove; linear-groove takes --compensation"),
    (["feed-drive-step", "--compensation", "none"], "--compensation applies to linear-groove"),
    (["linear-groove", "--set", "pmac.compensaton=none"],
     "unknown parameter 'pmac.compensaton'; did you mean 'pmac.compensation'?"),
    (["linear-groove", "--set", "pmac.tuning=forming"],
     "pmac.tuning is not a parameter of linear-groove's rig: it belongs to feed-drive-step, forming-hemisphere"),
])
def test_bad_settings_get_one_line_naming_them(argv: list[str], message: str,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", *argv, "--transport", "virtual", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


def test_agreeing_values_are_not_a_conflict_and_enums_work() -> None:
    a = experiment_rig("linear-groove", compensation=Compensation.DEFLECTION, values={"pmac.compensation": "deflection"})
    assert a.params["pmac.compensation"] == "deflection"
    b = experiment_rig("feed-drive-step", tuning=Tuning.FORMING)
    assert b.params["pmac.tuning"] == "forming"
    with pytest.raises(ParamError, match=r"did you mean 'daq\.sample_hz'"):
        experiment_rig("linear-groove", values={"daq.sample_hs": 752})
    with pytest.raises(ParamError, match="unknown experiment 'linear-grove'; did you mean linear-groove"):
        experiment_rig("linear-grove")


def test_the_settings_record_says_where_each_value_came_from(tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text("seed = 5\n[daq]\nsample_hz = 2273\n")
    rig, rec = build_rig(RigSettings("linear-groove", sets={"pmac.loop_hz": "752"}, config=cfg, duration_s=1.0))
    assert rec["presets"] == {"pmac.program": "linear-groove"}
    assert rec["config"] == {"file": str(cfg), "values": {"run.seed": 5, "daq.sample_hz": 2273.0}}
    assert rec["set"] == {"pmac.loop_hz": 752.0}  # as the rig holds it
    assert (rec["seed"], rec["seed_from"], rec["duration_s"]) == (5, "--config", 1.0)
    assert rig.params["pmac.stop_after_s"] == 1.0


def test_params_all_lists_every_experiment_with_types(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["params", "--all"]) == 0
    out = capsys.readouterr().out
    lines = {ln.split()[0]: ln for ln in out.splitlines()}
    for exp in EXPERIMENTS.values():
        for p in exp.spec.declarations():
            assert p.key in lines, p.key
    assert " bool " in lines["pmac.autostart"] and "true or false" in lines["pmac.autostart"]
    assert "-inf" not in lines["pmac.autostart"]
    assert "[feed-drive-step, forming-hemisphere]" in lines["pmac.tuning"]
    assert "large_groove.tool" in lines and "[all]" in lines["run.seed"]
    assert main(["params", "--all", "--markdown"]) == 0
    assert "| `pmac.autostart` | bool | `true` |" in capsys.readouterr().out


@pytest.mark.parametrize(("argv"), [
    ["linear-groove", "--compensation", "deflection", "--set", "daq.sample_hz=752", "--seed", "3"],
    ["large-groove", "--tool", "3.0mm", "--compensation", "deflection"],
    ["feed-drive-step", "--tuning", "forming", "--duration", "1.5"],
    ["forming-hemisphere"],
])
def test_config_prints_toml_that_config_reads_back(argv: list[str], tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "rig.toml"
    assert main(["config", *argv, "-o", str(out)]) == 0
    text = out.read_text()
    assert text.startswith(f"# hilbridge config {argv[0]}")
    tomllib.loads(text)  # valid TOML
    name = argv[0]
    direct, _ = build_rig(_settings(argv))
    again = experiment_rig(name, config=out)
    assert again.params.as_dict() == direct.params.as_dict()
    # the device seeds follow run.seed again under another --seed
    other = experiment_rig(name, config=out, seed=9)
    assert all(v == 9 for k, v in other.params.items() if k.endswith(".seed"))
    assert main(["config", *argv, "--changed"]) == 0
    changed = capsys.readouterr().out
    assert experiment_rig(name, config=_write(tmp_path / "changed.toml", changed)).params.as_dict() \
        == direct.params.as_dict()


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _settings(argv: list[str]) -> RigSettings:
    """The settings `hilbridge config ARGV` builds its rig from (its own parser)."""
    ap = argparse.ArgumentParser()
    register(ap.add_subparsers())
    a = ap.parse_args(["config", *argv])
    return RigSettings(a.experiment, Options(a.compensation, a.tuning, a.tool), parse_sets(a.sets), a.config, a.seed,
                       a.duration)


def test_the_example_config_is_valid_and_says_what_it_sets() -> None:
    path = REPO / "examples" / "rig.toml"
    rig = experiment_rig("linear-groove", config=path)
    assert rig.params["pmac.compensation"] == "deflection" and rig.params["run.seed"] == 1
    text = path.read_text()
    body = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#") and "=" in ln]
    comments = sum(1 for ln in text.splitlines() if ln.lstrip().startswith("#"))
    assert comments > len(body)  # commented


def test_import_bridge_loads_nothing_else() -> None:
    # python-can imports bridge.transports.hub_client / bridge.recording.mcap_io through the package:
    # the API behind `from bridge import run_experiment` must not come with it
    code = ("import sys, bridge; print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('bridge', 'numpy', 'firmware_sim', 'protocols', 'matplotlib', 'can')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "['bridge', 'bridge.provenance']"
    code = "import bridge; print(bridge.run_experiment.__module__, bridge.__version__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split()[0] == "bridge.experiments.run"


def test_api_accepts_strings_and_enums_and_refuses_bad_ones() -> None:
    from bridge import Transport, run_experiment

    with pytest.raises(ParamError, match="transport 'virtul' is not one of"):
        run_experiment("linear-groove", transport="virtul", duration_s=0.1)
    with pytest.raises(ParamError, match="--compensation 'deflect' is not one of none, depth, deflection"):
        run_experiment("linear-groove", compensation="deflect", transport=Transport.VIRTUAL, duration_s=0.1)
