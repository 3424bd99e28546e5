"""docs/architecture.md matches the tree: every module of bridge/ is named in its module map."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_bridge_module_is_in_the_module_map() -> None:
    doc = (ROOT / "docs" / "architecture.md").read_text()
    modules = sorted(p for p in (ROOT / "bridge").rglob("*.py") if p.stem not in ("__init__", "__main__"))
    assert modules, "no bridge modules found"
    missing = [str(p.relative_to(ROOT)) for p in modules if f"`{p.name}`" not in doc and f"{p.stem}.py" not in doc]
    assert not missing, f"docs/architecture.md does not name: {', '.join(missing)}"


def test_every_subpackage_is_a_layer_in_the_import_contract() -> None:
    text = (ROOT / "pyproject.toml").read_text()
    packages = sorted(p.parent.name for p in (ROOT / "bridge").glob("*/__init__.py"))
    missing = [p for p in packages if f'"{p}"' not in text and f"| {p}" not in text and f"{p} |" not in text]
    assert not missing, f"subpackages outside the layer contract: {missing}"
