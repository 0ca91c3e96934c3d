"""Command lines: `train` (train.py, o2a-train) and `evaluate` (eval.py, o2a-eval).

The other commands live beside their code: `o2a_jax.inference.predict` (o2a-predict),
`o2a_jax.convert` (o2a-convert), `o2a_jax.data.shards_cli` (o2a-shards), `o2a_jax.compare`
(o2a-compare). Each module's `entry_point()` is its `[project.scripts]` entry point.
"""

from __future__ import annotations

import sys
from collections.abc import Callable


def run_main(main: Callable[[], int]) -> None:
    """Huge pages on the CPU backend (`host_memory.reexec_with_huge_pages`, once, before any
    XLA buffer exists), then `main()` as the exit status: the train and eval entry points."""
    from o2a_jax import host_memory

    host_memory.reexec_with_huge_pages()
    sys.exit(main())
