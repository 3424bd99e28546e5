"""A run is bit-identical on every transport (virtual time), and on the bus-free baseline.

The rig's three devices exchange only frames; only the virtual-time rules decide when a
device may move, so neither arrival order nor host speed can change a result.
"""

from __future__ import annotations

import pytest

from bridge.analysis.groove import summarize
from bridge.analysis.hashing import logs_hash
from bridge.experiments.registry import EXPERIMENTS, experiment_rig
from bridge.rig.orchestrate import run_rig
from bridge.transports.busmap import Transport

DURATION_S = 0.25  # long enough to be in the groove (it starts after 0.1 s) and cutting


def _run(transport: Transport, **values: object) -> tuple[str, str, int]:
    rig = experiment_rig("linear-groove", compensation="deflection", duration_s=DURATION_S,
                         values={"run.input_timeout_s": 120.0, **values})  # type: ignore[arg-type]
    out = run_rig(rig, transport)
    s = summarize(EXPERIMENTS["linear-groove"], rig, out)
    return s["profile_sha256"], logs_hash(out.logs), sum(out.frames.values())


@pytest.fixture(scope="module")
def reference() -> tuple[str, str, int]:
    return _run(Transport.VIRTUAL)


def test_bus_free_baseline_equals_virtual(reference: tuple[str, str, int]) -> None:
    assert _run(Transport.DIRECT)[:2] == reference[:2]


def test_three_processes_on_the_hub_equal_one_process(reference: tuple[str, str, int]) -> None:
    profile, logs, frames = _run(Transport.HUB)
    assert (profile, logs) == reference[:2]
    assert frames > 1000  # they really talked: ~5,500 frames per simulated second


def test_a_parameter_change_changes_the_hash(reference: tuple[str, str, int]) -> None:
    assert _run(Transport.DIRECT, **{"run.seed": 2})[1] != reference[1]


@pytest.mark.vcan
def test_three_processes_on_vcan_equal_one_process(reference: tuple[str, str, int]) -> None:
    profile, logs, _ = _run(Transport.SOCKETCAN)
    assert (profile, logs) == reference[:2]
