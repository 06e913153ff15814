"""The package's imports flow one way: a walk of every module's imports (static, from the source,
lazy imports inside functions included) finds no cycle."""

from __future__ import annotations

import ast
from pathlib import Path

import dmfd_jax

PKG = Path(dmfd_jax.__file__).resolve().parent


def import_graph() -> dict[str, set[str]]:
    """module -> the package modules it imports (a submodule's implicit import of its parent
    package's ``__init__`` is not an edge: Python runs it first, whatever the parent imports)."""
    mods: dict[str, tuple[Path, bool]] = {}
    for p in PKG.rglob("*.py"):
        parts = ["dmfd_jax", *p.relative_to(PKG).with_suffix("").parts]
        is_pkg = parts[-1] == "__init__"
        mods[".".join(parts[:-1] if is_pkg else parts)] = (p, is_pkg)
    graph: dict[str, set[str]] = {}
    for name, (p, is_pkg) in mods.items():
        here = name.split(".") if is_pkg else name.split(".")[:-1]
        deps: set[str] = set()
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = ".".join(here[: len(here) - node.level + 1] + [node.module or ""]).rstrip(".") \
                    if node.level else node.module or ""
                for a in node.names:
                    deps.add(f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base)
        graph[name] = {d for d in deps if d in mods and d != name}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(v: str) -> list[str] | None:
        state[v] = 1
        path.append(v)
        for w in sorted(graph[v]):
            if state.get(w) == 1:
                return path[path.index(w):] + [w]
            if w not in state and (cycle := visit(w)):
                return cycle
        path.pop()
        state[v] = 2
        return None

    for v in sorted(graph):
        if v not in state and (cycle := visit(v)):
            return cycle
    return None


def test_the_walk_sees_the_package():
    graph = import_graph()
    assert {"dmfd_jax.types", "dmfd_jax.env", "dmfd_jax.tasks", "dmfd_jax.training.trainer",
            "dmfd_jax.training.loop"} <= set(graph)
    assert "dmfd_jax.tasks" in graph["dmfd_jax.env"]  # the registry imports the tasks (a lazy import counts)
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]


def test_no_import_cycles():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_types_import_nothing_of_ours():
    assert import_graph()["dmfd_jax.types"] == set()
