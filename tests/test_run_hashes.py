"""tools/run_hashes.py: one run's hashes array by array, and the comparison of two machines' files."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType

REPO = Path(__file__).resolve().parents[1]


def _tool() -> ModuleType:
    spec = importlib.util.spec_from_file_location("run_hashes", REPO / "tools" / "run_hashes.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_same_run_same_hashes_and_a_changed_array_is_named(tmp_path: Path) -> None:
    tool = _tool()
    here = tmp_path / "here.json"
    assert tool.main(["-o", str(here), "--duration", "0.15"]) == 0
    a = json.loads(here.read_text())
    assert len(a["arrays"]) > 50 and a["logs_sha256"] != a["profile_sha256"]
    assert tool.main(["--compare", str(here), str(here)]) == 0
    b = json.loads(here.read_text())
    b["arrays"]["machine/force_true_n"] = "0" * 64
    b["logs_sha256"] = "f" * 64
    there = tmp_path / "there.json"
    there.write_text(json.dumps(b))
    lines = tool.compare(a, b)
    assert "logs_sha256: DIFFERS" in lines and "profile_sha256: same" in lines
    assert lines[-1] == f"arrays that differ: 1 of {len(a['arrays'])}: machine/force_true_n"
    assert tool.main(["--compare", str(here), str(there)]) == 1
    assert tool.main(["--compare", str(here), str(tmp_path / "missing.json")]) == 2
