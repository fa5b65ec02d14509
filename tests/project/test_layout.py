"""The package layout: every import inside gentlegrasp goes down the stack, and only sim imports sim."""

from __future__ import annotations

import ast
from pathlib import Path

import gentlegrasp

# Bottom to top: a subpackage may import itself and the ones before it (README, "Layout").
LAYERS = ("comms", "node", "hand", "vision", "tactile", "grasp", "arm", "handover", "viz", "logs", "system", "sim")
PKG = Path(gentlegrasp.__file__).parent


def _imports(path: Path, package: str) -> list[tuple[int, str]]:
    """(line, imported gentlegrasp module) for every import in the file, those inside functions too."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names if a.name.startswith("gentlegrasp.")]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod == "gentlegrasp" or mod.startswith("gentlegrasp."):
                names = [f"{mod}.{a.name}" for a in node.names] if mod.count(".") == 0 else [mod]
                out += [(node.lineno, n) for n in names]
    return out


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in LAYERS else None


def test_every_module_is_in_a_subpackage() -> None:
    top = sorted(p.name for p in PKG.glob("*.py") if p.name != "__init__.py")
    assert top == [], f"modules outside the subpackages: {top}"
    assert sorted(d.name for d in PKG.iterdir() if (d / "__init__.py").exists()) == sorted(LAYERS)


def test_imports_only_go_down_and_the_core_never_imports_sim() -> None:
    wrong = []
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG.parent).with_suffix("")
        package = ".".join(rel.parts[:-1]) if path.name != "__init__.py" else ".".join(rel.parts)
        own = _layer(package + ".x") if package != "gentlegrasp" else None
        for line, mod in _imports(path, package):
            theirs = _layer(mod)
            if own is None or theirs is None or theirs == own:
                continue
            if LAYERS.index(theirs) > LAYERS.index(own):
                wrong.append(f"{rel}.py:{line} ({own}) imports {mod} ({theirs})")
    assert wrong == [], "imports going up the stack:\n" + "\n".join(wrong)


def test_tests_mirror_the_packages() -> None:
    """Every test file sits in tests/<subpackage>/, or in faults/, whole/ or project/ (README, "Layout")."""
    tests = Path(__file__).resolve().parents[1]
    allowed = set(LAYERS) | {"faults", "whole", "project"}
    stray = sorted(str(p.relative_to(tests)) for p in tests.rglob("test_*.py") if p.parent.name not in allowed
                   or p.parent.parent != tests)
    assert stray == [], f"test files outside tests/<package>/: {stray}"
    assert (tests / "whole").is_dir() and any((tests / "whole").glob("test_*.py"))
