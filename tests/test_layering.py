"""Architecture rules (docs/NOTATION.md, STYLE.md): a stage imports only core and earlier stages,
and exactly one module (the render bridge) imports both torch and Mitsuba/Dr.Jit."""
from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "diffcap"
ORDER = ["core", "stage", "performer", "capture", "recover", "validation", "dataset", "asset"]
BRIDGE = {"asset/render_bridge.py"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    rel_pkg = path.relative_to(PKG).parts[:-1]
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = list(rel_pkg[: len(rel_pkg) - node.level + 1])
                mod = ".".join(["diffcap", *base] + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            names.add(mod)
            names.update(f"{mod}.{a.name}" for a in node.names)
    return names


def _stage_of(mod: str) -> str | None:
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 and parts[0] == "diffcap" and parts[1] in ORDER else None


def test_stages_import_only_earlier_stages():
    bad = []
    for f in PKG.rglob("*.py"):
        rel = f.relative_to(PKG)
        if len(rel.parts) < 2 or rel.parts[0] not in ORDER:
            continue
        mine = ORDER.index(rel.parts[0])
        for mod in _imports(f):
            st = _stage_of(mod)
            if st is not None and ORDER.index(st) > mine:
                bad.append(f"{rel}: imports {mod}")
    assert not bad, "\n".join(bad)


def test_one_bridge_between_torch_and_mitsuba():
    both = []
    for f in PKG.rglob("*.py"):
        roots = {m.split(".")[0] for m in _imports(f)}
        if "torch" in roots and roots & {"mitsuba", "drjit"}:
            both.append(f.relative_to(PKG).as_posix())
    assert set(both) <= BRIDGE, f"modules importing torch and mitsuba/drjit: {both}"


def _modules_importing(prefix: str):
    for f in PKG.rglob("*.py"):
        hits = sorted(m for m in _imports(f) if m == prefix or m.startswith(prefix + "."))
        if hits:
            yield f.relative_to(PKG), hits


def test_only_tests_and_benchmarks_import_the_testing_helpers():
    bad = [f"{rel}: imports {hits[0]}" for rel, hits in _modules_importing("diffcap.testing")
           if rel.parts[0] != "testing"]
    assert not bad, "\n".join(bad)


def test_the_chain_never_imports_validation():
    """Validation compares with truth; recovery, the training set and the asset never see it."""
    chain = {"recover", "dataset", "asset"}
    bad = [f"{rel}: imports {hits[0]}" for rel, hits in _modules_importing("diffcap.validation")
           if rel.parts[0] in chain]
    assert not bad, "\n".join(bad)
