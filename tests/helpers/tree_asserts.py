"""Leaf-by-leaf comparisons: two pytrees to a tolerance (the parallel-step tests), two flat
{key: array} tables bitwise (the conversion tests)."""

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


def assert_flat_identical(a, b):
    """Two {key: array} tables with the same keys, dtypes, shapes and bytes; a mismatch names
    its key."""
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert a[k].tobytes() == b[k].tobytes(), k
