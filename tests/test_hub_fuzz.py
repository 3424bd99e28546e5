"""The hub under a few thousand mutated commands (tests/_hub_fuzz.py; benchmarks/fuzz.py runs it
for 100,000 and more): nothing escapes, every command has one effect, no good frame is lost."""

from __future__ import annotations

import logging

import pytest

from bridge.transports.hub import HubServer
from tests._hub_fuzz import mutants, run_hub_fuzz

N_INPUTS = 3000


def test_mutants_are_deterministic_and_varied() -> None:
    a, b = mutants(7), mutants(7)
    first = [next(a) for _ in range(500)]
    assert first == [next(b) for _ in range(500)]
    assert len(set(first)) > 400
    assert any(len(m) > 4300 for m in first)  # fields past Python's int-digits limit
    assert any(b">" in m for m in first) and any(b"<" not in m for m in first)


@pytest.mark.parametrize("seed", [15, 16])
def test_hub_survives_mutated_commands_and_loses_no_good_frame(
    seed: int, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.INFO), HubServer(port=0, max_bad_lines=10**9) as hub:
        counts = run_hub_fuzz(hub.port, N_INPUTS // 2, seed=seed)
        assert hub.disconnect_count == 0
    assert counts.findings == []
    assert counts.inputs == N_INPUTS // 2
    assert counts.error_replies > counts.inputs // 2  # most mutants are refused, with a reason
    assert counts.frames_forwarded > counts.inputs  # the markers, and the mutants still valid
    bad = [r for r in caplog.records if r.levelno >= logging.ERROR or r.exc_info]
    assert bad == [], [r.getMessage() for r in bad[:3]]
