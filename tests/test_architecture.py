"""The layout of docs/ARCHITECTURE.md, checked on every run: parts depend on each other in one
direction only, no file imports another in a cycle, and no module reaches into another's
private names. Every import is read, also those inside functions."""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "ca_env"

#: part -> the parts it may import (the one direction of docs/ARCHITECTURE.md)
ALLOWED = {
    "core": set(),
    "rulelang": {"core"},
    "verify": {"core", "rulelang"},
    "runtime": {"core", "rulelang"},
    "search": {"core", "rulelang", "verify", "bench"},  # bench: the train split it screens on
    "policies": {"core", "rulelang"},
    "envs": {"core", "rulelang", "policies"},
    "bench": {"core", "rulelang", "policies", "envs"},
    # (and the package itself, for ca_env.__version__: `ca-env --version`)
    "cli": {"core", "rulelang", "policies", "envs", "bench", "verify", "runtime", "search", "package"},
    "package": {"envs"},  # ca_env/__init__.py: make, make_aec, make_vec, register, registry
}


def module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def part_of(module: str) -> str:
    pieces = module.split(".")
    if len(pieces) == 1:
        return "package"
    return "cli" if pieces[1] in ("cli", "warmup") else pieces[1]  # warmup.py: `ca-env warmup`


def imports_of(path: Path, modules: set[str]) -> list[tuple[str, list[str], int]]:
    """(imported ca_env module, names taken from it, line) for every import in the file."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    me = module_name(path)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "ca_env":
                    out.append((alias.name, [], node.lineno))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != "ca_env":
                continue
            names = [a.name for a in node.names]
            submodules = [f"{target}.{n}" for n in names if f"{target}.{n}" in modules]
            for sub in submodules:  # "from ca_env.core import kernels" imports a module
                out.append((sub, [], node.lineno))
            rest = [n for n in names if f"{target}.{n}" not in modules]
            if rest or not submodules:
                out.append((target, rest, node.lineno))
    return out


def project_graph() -> tuple[dict[str, set[str]], list[tuple[str, str, list[str], int]]]:
    files = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = defaultdict(set)
    edges = []
    for mod, path in files.items():
        graph[mod]
        for target, names, line in imports_of(path, set(files)):
            if target not in files:
                target = target.rpartition(".")[0] if target.rpartition(".")[0] in files else target
            edges.append((mod, target, names, line))
            if target in files and target != mod:
                graph[mod].add(target)
    return graph, edges


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's algorithm: the components with more than one file are the import cycles."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


GRAPH, EDGES = project_graph()


def test_the_graph_sees_imports_inside_functions() -> None:
    # ca_env/cli.py imports the bench CLI only inside a function: it must still be an edge
    assert "ca_env.bench.cli" in GRAPH["ca_env.cli"]
    assert len(GRAPH) > 40


def test_no_import_cycles_between_files() -> None:
    assert strongly_connected(GRAPH) == []


def test_parts_depend_in_one_direction() -> None:
    bad = sorted(
        f"{mod}:{line} imports {target} ({part_of(mod)} may import only {sorted(ALLOWED[part_of(mod)]) or 'nothing'})"
        for mod, target, _, line in EDGES
        if part_of(target) != part_of(mod) and part_of(target) not in ALLOWED[part_of(mod)]
    )
    assert bad == []


def test_core_imports_nothing_outside_core() -> None:
    bad = [f"{m}:{line} -> {t}" for m, t, _, line in EDGES if part_of(m) == "core" and part_of(t) != "core"]
    assert bad == []


def test_no_private_names_across_modules() -> None:
    bad = sorted(
        f"{mod}:{line} takes {name} from {target}"
        for mod, target, names, line in EDGES
        for name in names
        if name.startswith("_") and not name.startswith("__") and target != mod
    )
    assert bad == []


@pytest.mark.parametrize("part", sorted(p for p in ALLOWED if p not in ("cli", "package")))
def test_every_part_is_documented(part: str) -> None:
    text = (PACKAGE.parent / "docs" / "ARCHITECTURE.md").read_text(encoding="utf-8")
    if (PACKAGE / part).is_dir():
        assert f"{part}/" in text
