"""The package's import structure: no import circle between o2a_jax modules, and evaluation /
inference never import training (`o2a_jax.train`); they read runs through o2a_jax.experiment
and o2a_jax.checkpoint.

The graph is read from the source (ast): every `import` / `from ... import` of an o2a_jax
module anywhere in a file, function-level imports included, resolved to module files.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "o2a_jax"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _resolve(name: str, modules: set[str]) -> str | None:
    """`name` or its longest prefix that is a module of the package."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def import_graph() -> dict[str, set[str]]:
    """{module: o2a_jax modules it imports} (a `from pkg import name` counts `pkg.name` when
    that is a module, else `pkg`)."""
    files = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    modules = set(files)
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        edges = set()
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")
                    anchor = anchor[: len(anchor) - node.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                targets = [f"{base}.{alias.name}" for alias in node.names] + [base]
            for target in targets:
                found = _resolve(target, modules)
                if found and found != name and found != "o2a_jax":
                    edges.add(found)
        graph[name] = edges
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        state[node] = 2
        stack.pop()
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_the_graph_reader_sees_relative_and_function_level_imports():
    graph = import_graph()
    assert "o2a_jax.inference.predictors" in graph["o2a_jax.inference.estimator"]  # relative
    assert "o2a_jax.train.loop" in graph["o2a_jax.cli.train"]  # inside a function
    assert "o2a_jax.train.sharding" in graph["o2a_jax.train.loop"]  # from pkg import module
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_circle_between_package_modules():
    assert _cycle(import_graph()) is None


def test_eval_and_inference_never_import_training():
    offending = {
        (module, target)
        for module, targets in import_graph().items()
        if module.startswith(("o2a_jax.eval", "o2a_jax.inference"))
        for target in targets
        if target.startswith("o2a_jax.train")
    }
    assert not offending, sorted(offending)
