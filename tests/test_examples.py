"""The scripts in examples/ run as documented (docs/python-api.md)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_run_from_python_example(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, str(REPO / "examples" / "run_from_python.py"), "--duration", "0.5",
                           "--out", str(tmp_path)], capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("max |profile error|") and "daq.sample_hz = 752" in lines[0]
    assert "PMAC loop: 752.0 Hz" in lines[1]
    assert "logs bit-identical: True" in lines[2]
    assert (tmp_path / "report" / "report.md").is_file() and (tmp_path / "run.mcap").is_file()
