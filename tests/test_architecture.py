"""The package's shape: no import cycle, nothing in `common/` imports `services/`, and each
subpackage of `common/` imports only those below it (docs/design.md §1: the layout).

Imports are read from the source with `ast` (function-level imports included), so a lazy import
that would close a cycle at run time is caught too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "services")
# Lowest first: a subpackage may import itself and those before it, never one after it.
LAYERS = ("model", "wire", "control", "sim", "learn", "yardstick")


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for p in (ROOT / pkg).rglob("*.py"):
            name = ".".join(p.relative_to(ROOT).with_suffix("").parts)
            mods[name.removesuffix(".__init__")] = p
    return mods


def _resolve(name: str, mods: dict[str, Path]) -> str | None:
    while name and name not in mods:
        name = name.rpartition(".")[0]
    return name or None


def import_graph() -> dict[str, set[str]]:
    """Module → the project's modules it imports (anywhere in its source)."""
    mods = _modules()
    edges: dict[str, set[str]] = {m: set() for m in mods}
    for m, p in mods.items():
        pkg = m if p.name == "__init__.py" else m.rpartition(".")[0]
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"), str(p))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                    base = ".".join([*up, base] if base else up)
                targets = [base] + [f"{base}.{a.name}" for a in node.names]
            else:
                continue
            for t in targets:
                r = _resolve(t, mods)
                if r and r != m:
                    edges[m].add(r)
    return edges


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for root in edges:
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(edges[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    x = stack.pop()
                    on_stack.discard(x)
                    comp.append(x)
                    if x == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def layer(mod: str) -> int | None:
    """The layer of a module of common/ (its subpackage's place in LAYERS); None elsewhere."""
    parts = mod.split(".")
    return LAYERS.index(parts[1]) if len(parts) > 1 and parts[0] == "common" and parts[1] in LAYERS else None


def into_services(edges: dict[str, set[str]]) -> list[str]:
    """The imports of services/ from common/, as "module -> module"."""
    return sorted(f"{m} -> {t}" for m, ts in edges.items() if m.startswith("common") for t in ts
                  if t.startswith("services"))


def stray_modules(edges: dict[str, set[str]]) -> list[str]:
    """Modules of common/ outside its subpackages."""
    return [m for m in edges if m.startswith("common.") and layer(m) is None]


def upward(edges: dict[str, set[str]]) -> list[str]:
    """The imports within common/ of a higher layer, as "module -> module"."""
    return sorted(f"{m} -> {t}" for m, ts in edges.items() if layer(m) is not None for t in ts
                  if layer(t) is not None and layer(t) > layer(m))  # type: ignore[operator]


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    return import_graph()


def test_no_import_cycles(graph):
    assert cycles(graph) == []


def test_common_never_imports_services(graph):
    assert into_services(graph) == []


def test_common_subpackages_import_only_those_below(graph):
    assert stray_modules(graph) == [], f"modules of common/ outside its subpackages {LAYERS}"
    assert upward(graph) == []


def test_the_checks_can_fail():
    """Each rule, run on a planted graph, finds what was planted there and nothing else."""
    planted = {"common.model.a": {"common.sim.b"}, "common.sim.b": {"common.model.a", "common.model.d"},
               "common.model.d": set(), "common.wire.c": {"services.x", "common.model.d"}, "services.x": set(),
               "common.loose": set()}
    assert cycles(planted) == [["common.model.a", "common.sim.b"]]
    assert upward(planted) == ["common.model.a -> common.sim.b"]  # sim → model is downward: allowed
    assert into_services(planted) == ["common.wire.c -> services.x"]
    assert stray_modules(planted) == ["common.loose"]


def test_the_graph_holds_the_real_imports(graph):
    """Rules run on an empty graph would pass anything: it holds imports at module level, in functions, relative."""
    assert "common.learn.qfunction" in graph["common.learn.fqi"]
    assert "common.learn.qmodel" in graph["common.learn.fqi"]  # imported inside load_policy
    assert "services.cli.bus" in graph["services.cli.monitor"]
