"""The package's import structure: layers, no import circle, and evaluation / inference never
running training code (`o2a_jax.train`); they read runs through o2a_jax.experiment and
o2a_jax.checkpoint.

Layers, lowest first, by the name under o2a_jax (a module or package; the package root is L0).
A module imports only modules of its own layer or lower:

    L0  config command platforms hardware host_memory checkpoint geometry nn render
    L1  models metrics run_config
    L2  data convert
    L3  experiment
    L4  inference
    L5  eval train
    L6  parity tpu_compile
    L7  cli compare

L0 are leaves (the standard library, numpy, JAX, Flax, orbax); L7 are the command lines that
combine the layers below (the other commands live beside their code).

The graph is read from the source (ast): every `import` / `from ... import` of an o2a_jax
module anywhere in a file, function-level imports included, resolved to module files.
"""

from __future__ import annotations

import ast
import functools
import re
import subprocess
import sys
from pathlib import Path

from helpers.reference_paths import REPO

PACKAGE = REPO / "o2a_jax"
LAYERS = {
    name: int(level)
    for level, names in re.findall(r"^    L(\d)  (.+)$", __doc__, re.MULTILINE)
    for name in names.split()
}
"""{name under o2a_jax: layer} from the module docstring's table."""


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _resolve(name: str, modules: set[str]) -> str | None:
    """`name` or its longest prefix that is a module of the package."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


@functools.cache
def import_graph() -> dict[str, set[str]]:
    """{module: o2a_jax modules it imports} (a `from pkg import name` counts `pkg.name` when
    that is a module, else `pkg`); read once per test session, never modified."""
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


def _layer(module: str) -> int | None:
    """The layer of an o2a_jax module (by its name under o2a_jax), None when unplaced."""
    parts = module.split(".")
    return LAYERS.get(parts[1]) if len(parts) > 1 else 0


def _with_parents(module: str) -> list[str]:
    """`module` and the packages above it below the root (importing it runs them all)."""
    parts = module.split(".")
    return [".".join(parts[:n]) for n in range(len(parts), 1, -1)]


def imported_by(graph: dict[str, set[str]], module: str) -> set[str]:
    """Every package module importing `module` may run: its imports, the packages above them,
    and theirs, transitively (function-level imports included)."""
    seen: set[str] = set()
    todo = [module]
    while todo:
        for target in graph.get(todo.pop(), ()):
            for found in _with_parents(target):
                if found not in seen:
                    seen.add(found)
                    todo.append(found)
    return seen


def test_the_layer_table_and_the_transitive_reader():
    assert sorted(set(LAYERS.values())) == list(range(8))
    assert (_layer("o2a_jax"), _layer("o2a_jax.train.loop"), _layer("o2a_jax.cli")) == (0, 5, 7)
    assert _layer("o2a_jax.no_such_module") is None
    graph = {"o2a_jax.a": {"o2a_jax.b.c"}, "o2a_jax.b": {"o2a_jax.d"}, "o2a_jax.d": set()}
    assert imported_by(graph, "o2a_jax.a") == {"o2a_jax.b.c", "o2a_jax.b", "o2a_jax.d"}


def test_each_module_imports_only_its_own_layer_or_lower():
    graph = import_graph()
    assert not sorted(m for m in graph if _layer(m) is None), "modules missing from the table"
    upward = sorted(
        (module, target)
        for module, targets in graph.items()
        for target in targets
        if _layer(target) > _layer(module)
    )
    assert not upward, upward


def _is_training(module: str) -> bool:
    return module.split(".")[:2] == ["o2a_jax", "train"]


def test_eval_and_inference_never_import_training():
    graph = import_graph()
    offending = {
        (module, target)
        for module in graph
        if module.startswith(("o2a_jax.eval", "o2a_jax.inference"))
        for target in imported_by(graph, module)
        if _is_training(target)
    }
    assert not offending, sorted(offending)


def test_importing_every_eval_and_inference_module_runs_no_training_module():
    """The same at run time, dynamic imports included: a fresh interpreter imports each module
    of o2a_jax.eval and o2a_jax.inference, then lists the o2a_jax.train modules it loaded."""
    code = (
        "import importlib, pkgutil, sys\n"
        "import o2a_jax.eval, o2a_jax.inference\n"
        "for package in (o2a_jax.eval, o2a_jax.inference):\n"
        "    for info in pkgutil.walk_packages(package.__path__, package.__name__ + '.'):\n"
        "        importlib.import_module(info.name)\n"
        "train = [m for m in sys.modules if m.split('.')[:2] == ['o2a_jax', 'train']]\n"
        "print(len(sys.modules), train)\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=REPO
    )
    assert res.returncode == 0, res.stderr
    count, loaded = res.stdout.split(" ", 1)
    assert int(count) > 100 and loaded.strip() == "[]", res.stdout
