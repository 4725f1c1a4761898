"""Architecture rules (docs/NOTATION.md, STYLE.md): a stage imports only core and earlier stages,
and exactly one module (the render bridge) imports both torch and Mitsuba/Dr.Jit."""
from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "diffcap"
ORDER = ["core", "stage", "performer", "capture", "recover", "validation", "dataset", "asset", "evaluation", "apps"]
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


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG).with_suffix("")
    parts = ["diffcap", *rel.parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """diffcap module -> the diffcap modules it imports, at module level or inside functions."""
    files = {_module_name(f): f for f in PKG.rglob("*.py")}
    graph = {}
    for name, f in files.items():
        deps = set()
        for imp in _imports(f):
            parts = imp.split(".")
            # the longest prefix that is a module (``from .x import name`` also lists ``x.name``)
            for k in range(len(parts), 0, -1):
                cand = ".".join(parts[:k])
                if cand in files:
                    if cand != name:
                        deps.add(cand)
                    break
        graph[name] = deps
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):  # recursion depth is bounded by the module count (~150)
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def test_cycle_check_finds_function_level_cycles():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"e"}}
    assert import_cycles(g) == [["a", "b", "c"]]
    assert import_cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles():
    """No two diffcap modules import each other, directly or through others, even inside functions."""
    cycles = import_cycles(import_graph())
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)
