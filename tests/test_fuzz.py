"""Seeded fuzz loops in the suite: SLCAN, the PMAC host link, the rig config (TOML and --set).

Every damaged input is taken or refused the documented way, never a traceback; the
decoders' loop is in tests/test_decode_robust.py. benchmarks/fuzz_inputs.py runs the same
loops for as long as asked (docs/reliability.md has the figures).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from _fuzz_inputs import fuzz_config, fuzz_host_link, fuzz_slcan, fuzz_slcan_frames

pytestmark = pytest.mark.timeout(600)


def test_slcan_command_lines() -> None:
    c = fuzz_slcan(5000, seed=1)
    assert c.tracebacks == 0, "\n".join(c.failures)
    assert c.accepted > 50 and c.refused > 1000  # both paths are exercised


def test_slcan_frame_lines() -> None:
    c = fuzz_slcan_frames(5000, seed=1)
    assert c.tracebacks == 0, "\n".join(c.failures)
    assert c.accepted > 50 and c.refused > 1000


def test_host_link_byte_stream_into_a_running_pmac() -> None:
    c = fuzz_host_link(2000, seed=1)
    assert c.tracebacks == 0, "\n".join(c.failures)
    assert c.accepted > 200 and c.refused > 200


def test_config_toml_and_set(tmp_path: Path) -> None:
    c = fuzz_config(2000, tmp_path, seed=1)
    assert c.tracebacks == 0, "\n".join(c.failures)
    assert c.accepted > 20 and c.refused > 500


def test_a_number_too_long_for_python_in_toml_is_one_error(tmp_path: Path) -> None:
    """tomllib raises a bare ValueError for an integer of more than 4300 digits."""
    from bridge.rig.config import make_rig
    from firmware_sim.base import ParamError

    cfg = tmp_path / "rig.toml"
    cfg.write_text("[pmac]\nloop_hz = " + "9" * 5000 + "\n")
    with pytest.raises(ParamError, match="number too long to read"):
        make_rig(config=cfg)
