"""The package metadata says what the code does: one version, the license, and runtime
dependencies that are exactly what the installed packages import at module level."""

from __future__ import annotations

import ast
import importlib.metadata as md
import re
import sys
import tomllib
from pathlib import Path

import pytest

import bridge
from bridge.cli import main

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("protocols", "firmware_sim", "bridge")
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())


def _requirement_name(req: str) -> str:
    """``"dask[distributed]>=2024.1"`` -> ``"dask"`` (normalised as PEP 503 does)."""
    m = re.match(r"[A-Za-z0-9][A-Za-z0-9._-]*", req)
    assert m, req
    return re.sub(r"[-_.]+", "-", m.group(0)).lower()


#: Modules that only pytest imports (the pytest11 plugin): their imports count as a feature's.
PYTEST_PLUGINS = {REPO / (m.replace(".", "/") + ".py")
                  for m in PYPROJECT["project"]["entry-points"].get("pytest11", {}).values()}


def _third_party_imports() -> tuple[set[str], set[str]]:
    """Top-level module names of third-party imports in the installed packages:
    (imported when a module is imported, imported only inside a function or by pytest's plugin)."""
    ours = set(PACKAGES)
    at_import: set[str] = set()
    deferred: set[str] = set()
    for pkg in PACKAGES:
        for path in (REPO / pkg).rglob("*.py"):
            tree = ast.parse(path.read_text(), str(path))
            nested: set[int] = set()
            for fn in ast.walk(tree):
                if isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef) or path in PYTEST_PLUGINS:
                    nested.update(id(n) for n in ast.walk(fn) if n is not fn)
            for node in ast.walk(tree):
                names: list[str] = []
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                for name in names:
                    top = name.split(".")[0]
                    if top in ours or top in sys.stdlib_module_names or top == "__future__":
                        continue
                    (deferred if id(node) in nested else at_import).add(top)
    return at_import, deferred - at_import


def _distributions(modules: set[str]) -> set[str]:
    dists = md.packages_distributions()
    out: set[str] = set()
    for mod in modules:
        assert mod in dists, f"no installed distribution provides module {mod!r}"
        out.update(re.sub(r"[-_.]+", "-", d).lower() for d in dists[mod])
    return out


def test_one_version_source() -> None:
    assert "version" not in PYPROJECT["project"]
    assert "version" in PYPROJECT["project"]["dynamic"]
    assert PYPROJECT["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "bridge.provenance.__version__"}
    assert md.version("hilbridge") == bridge.__version__


def test_version_flag_prints_the_package_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"hilbridge {md.version('hilbridge')}"


def test_license_is_an_spdx_expression_with_its_file() -> None:
    assert PYPROJECT["project"]["license"] == "MIT"
    assert PYPROJECT["project"]["license-files"] == ["LICENSE"]
    text = (REPO / "LICENSE").read_text()
    assert text.startswith("MIT License") and "WITHOUT WARRANTY OF ANY KIND" in text
    meta = md.metadata("hilbridge")
    assert meta["License-Expression"] == "MIT"
    assert "LICENSE" in (meta.get_all("License-File") or [])
    # setuptools refuses a License :: classifier beside an expression (PEP 639)
    assert not [c for c in PYPROJECT["project"]["classifiers"] if c.startswith("License ::")]


def test_runtime_dependencies_are_what_the_packages_import() -> None:
    at_import, deferred = _third_party_imports()
    runtime = {_requirement_name(r) for r in PYPROJECT["project"]["dependencies"]}
    extras = {_requirement_name(r) for reqs in PYPROJECT["project"]["optional-dependencies"].values()
              for r in reqs}
    needed = _distributions(at_import)
    # Imported when the package is: a runtime dependency, and every runtime dependency is used.
    assert needed <= runtime, f"imported at module level but not a dependency: {sorted(needed - runtime)}"
    used = needed | _distributions(deferred)
    assert runtime <= used, f"dependencies nothing imports: {sorted(runtime - used)}"
    # Imported only where a feature is used (pyarrow, distributed): at least in an extra.
    missing = _distributions(deferred) - runtime - extras
    # distributed is installed by the dask[distributed] requirement
    missing.discard("distributed")
    assert not missing, f"imported in a function but in no extra: {sorted(missing)}"


def test_the_all_extra_names_every_other_extra() -> None:
    extras = PYPROJECT["project"]["optional-dependencies"]
    (everything,) = extras["all"]
    named = set(re.fullmatch(r"hilbridge\[([a-z,]+)\]", everything).group(1).split(","))  # type: ignore[union-attr]
    assert named == set(extras) - {"all"}
