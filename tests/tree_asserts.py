"""Leaf-by-leaf comparison of two pytrees for the parallel-step tests."""

from __future__ import annotations

import jax
import numpy as np


def assert_trees_close(got, want, rtol=1e-5, atol=1e-7):
    """Every leaf of `got` close to the matching leaf of `want` (same structure); the failing
    leaf's path is named."""
    for (path, g), w in zip(
        jax.tree_util.tree_leaves_with_path(got), jax.tree.leaves(want), strict=True
    ):
        np.testing.assert_allclose(
            np.asarray(g), np.asarray(w), rtol=rtol, atol=atol, err_msg=jax.tree_util.keystr(path)
        )
