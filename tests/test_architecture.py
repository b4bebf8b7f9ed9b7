"""The import rules of docs/architecture.md, read from the source of every module.

Every ``import`` counts, including the ones inside functions (the deferred heavy imports),
because a deferred import is still a dependency: a cycle through one breaks as soon as the
function runs at import time somewhere, and a framework module that imports a stage inside a
function still knows which stages exist.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("bkind", "pipeline", "stages", "classifiers", "evaluation")

#: Which top-level packages each package may import (docs/architecture.md, "Packages").
ALLOWED = {
    "pipeline": {"pipeline"},
    "classifiers": {"pipeline", "classifiers"},
    "evaluation": {"pipeline", "evaluation"},
    "stages": {"pipeline", "classifiers", "evaluation", "stages"},
    "bkind": set(PACKAGES),
}

#: Stage-to-stage imports that are allowed, and why: a stage reads another stage's output
#: through the store, never its code, except where it runs that stage's model.
STAGE_TO_STAGE = {("heatmaps", "discover"): "heatmaps runs the discover stage's trained model"}


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            parts = f.relative_to(ROOT).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = f
    return mods


MODULES = _modules()


def _targets(module: str, path: Path, node: ast.Import | ast.ImportFrom) -> set[str]:
    """The project modules an import statement loads (``from a import b``: ``a.b`` if a module)."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        base = node.module or ""
        if node.level:
            package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
            package = package[: len(package) - node.level + 1]
            base = ".".join([*package, base] if base else package)
        names = [base] + [f"{base}.{a.name}" for a in node.names]
    out = set()
    for name in names:
        # ``import a.b.c`` loads a, a.b and a.b.c; the deepest project module is the edge.
        while name and name not in MODULES:
            name = name.rpartition(".")[0]
        if name and name != module:
            out.add(name)
    return out


def _imports(tree: ast.AST):
    """Every import statement, except under ``if TYPE_CHECKING:`` (never run; for annotations)."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            yield from (i for n in node.orelse for i in _imports_in(n))
            continue
        yield from _imports_in(node)


def _imports_in(node: ast.AST):
    if isinstance(node, (ast.Import, ast.ImportFrom)):
        yield node
    else:
        yield from _imports(node)


def _graph() -> dict[str, set[str]]:
    graph = {}
    for module, path in MODULES.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        graph[module] = set().union(*(_targets(module, path, n) for n in _imports(tree)))
    return graph


GRAPH = _graph()


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        found.append(sorted(comp))
    return found


def test_the_graph_sees_deferred_and_relative_imports():
    # The checks below are only as good as the graph: it must hold the edges that a
    # top-level-only or absolute-only reading would miss, and none that never run.
    assert "pipeline.store" in GRAPH["pipeline.runner"]
    tree = ast.parse(
        "import a\nif TYPE_CHECKING:\n    import b\nelse:\n    import c\ndef f():\n    import d"
    )
    assert [n.names[0].name for n in _imports(tree)] == ["a", "c", "d"]
    assert "stages" in GRAPH["bkind.project"]
    deferred = {t for m, ts in GRAPH.items() if m.startswith("bkind.commands") for t in ts}
    assert "pipeline.runner" in deferred or "bkind.project" in deferred


def test_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle():
    cycles = _cycles(GRAPH)
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_package_imports_only_what_it_may(package):
    bad = sorted(
        f"{m} imports {t}"
        for m, targets in GRAPH.items()
        if m.split(".")[0] == package
        for t in targets
        if t.split(".")[0] not in ALLOWED[package]
    )
    assert not bad, "\n".join(bad)


def test_the_framework_core_knows_no_stage():
    core = ("pipeline.config", "pipeline.runner", "pipeline.store", "pipeline.stage")
    for m in core:
        assert not {t for t in GRAPH[m] if not t.startswith("pipeline")}, m


def test_stages_do_not_import_each_other():
    bad = []
    for m, targets in GRAPH.items():
        parts = m.split(".")
        if parts[0] != "stages" or len(parts) < 2:
            continue
        for t in targets:
            tp = t.split(".")
            if tp[0] == "stages" and len(tp) > 1 and tp[1] != parts[1]:
                if (parts[1], tp[1]) not in STAGE_TO_STAGE:
                    bad.append(f"{m} imports {t}")
    assert not bad, "\n".join(bad)
