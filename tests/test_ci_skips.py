"""In CI a test that skips for a missing package fails (tests/conftest.py): CI installs every
extra, so such a skip would hide a feature that never ran. Elsewhere it stays a skip."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent

INNER = '''
import pytest

def test_needs_a_missing_package():
    pytest.importorskip("hilbridge_no_such_module")

def test_skips_for_another_reason():
    pytest.skip("classic CAN only here")
'''


def _inner_run(tmp_path: Path, ci: str) -> str:
    (tmp_path / "test_inner.py").write_text(INNER)
    env = {**os.environ, "CI": ci, "PYTHONPATH": str(TESTS)}
    out = subprocess.run([sys.executable, "-m", "pytest", "-p", "conftest", "-p", "no:cacheprovider",
                          "-q", "-rA", "test_inner.py"], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=120, check=False)
    return out.stdout + out.stderr


@pytest.mark.parametrize("ci", ["true", "TRUE"])
def test_in_ci_a_skip_for_a_missing_package_fails(tmp_path: Path, ci: str) -> None:
    out = _inner_run(tmp_path, ci)
    assert "FAILED test_inner.py::test_needs_a_missing_package" in out
    assert "which CI does not allow: could not import 'hilbridge_no_such_module'" in out
    assert "SKIPPED [1] test_inner.py:8: classic CAN only here" in out
    assert "1 failed, 1 skipped" in out


def test_off_ci_it_stays_a_skip(tmp_path: Path) -> None:
    out = _inner_run(tmp_path, "")
    assert "2 skipped" in out and "failed" not in out
