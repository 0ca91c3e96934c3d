"""Load a benchmark script as a module for its tests.

The benchmarks are scripts, not package code: `load_benchmark("name")` executes
`benchmarks/name.py` with the benchmarks folder on sys.path, as when the script runs (for its
`common` module).
"""

import importlib.util
import sys
from types import ModuleType

from helpers.reference_paths import REPO

BENCHMARKS = REPO / "benchmarks"


def load_benchmark(name: str) -> ModuleType:
    """The module of `benchmarks/<name>.py`."""
    if str(BENCHMARKS) not in sys.path:
        sys.path.insert(0, str(BENCHMARKS))
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # as an import would (dataclasses look their module up there)
    spec.loader.exec_module(module)
    return module
