"""A node process rebuilds its rig from the whole-rig TOML the launcher wrote: the config must win."""

from __future__ import annotations

from pathlib import Path

import pytest

from bridge.experiments.registry import EXPERIMENTS, experiment_rig
from bridge.rig.orchestrate import node_command
from bridge.transports.busmap import BusMap


@pytest.mark.parametrize(("written", "rebuilt"), [
    ("forming-hemisphere", "feed-drive-step"),  # same rig, other presets
    ("sine-groove-1", "linear-groove"),
])
def test_config_beats_the_experiment_presets(tmp_path: Path, written: str, rebuilt: str) -> None:
    rig = experiment_rig(written, values={"run.seed": 7})
    cfg = tmp_path / "rig.toml"
    cfg.write_text(rig.to_toml())
    again = experiment_rig(rebuilt, config=cfg)
    assert again.params.as_dict() == rig.params.as_dict()
    # explicit settings still beat the file
    key = "run.seed"
    assert experiment_rig(rebuilt, config=cfg, values={key: 8}).params[key] == 8


def test_node_command_names_the_rig(tmp_path: Path) -> None:
    busmap = BusMap("virtual", {"control": "c", "sensor": "s"})
    cmd = node_command("pmac", busmap, tmp_path / "rig.toml", tmp_path, experiment="feed-drive-step")
    assert cmd[cmd.index("--experiment") + 1] == "feed-drive-step"
    assert EXPERIMENTS["feed-drive-step"].spec.name == "feed-drive"
