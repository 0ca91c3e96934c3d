"""Inference-only variables: precomputed Winograd kernels for a model whose weights are fixed.

A float32 3 x 3 stride-1 conv that `o2a_jax.nn.conv` runs as Winograd F(m x m, 3 x 3) transforms
its kernel (U = G g G^T, (m + 2)^2 Cin O floats) on every call; for a fixed set of weights that
work (reading the kernel, writing the transformed one) can be done once. `winograd_kernels`
returns those transformed kernels as the "winograd" variable collection, and
`with_winograd_kernels` adds it to the variables, so every later `model.apply` with them skips
the transforms.

Which convs use Winograd, and which tile, depends on the input shapes (`conv2d_nhwc`'s rule: the
batch size and map sizes), so the collection is built for the batch sizes and image size that
will be run: the model is traced abstractly (`jax.eval_shape`, no computation) per batch size
and every (conv, tile) seen is computed from the conv's `kernel`. A conv/tile not in the
collection (another batch size) falls back to the per-call transform: same numbers, only slower.

The collection is a cache of `params`: build it again after the weights change (training
variables never carry it: `train.py` applies {"params", "batch_stats"} only).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
from flax import traverse_util

from o2a_jax.nn.conv import WINOGRAD_COLLECTION
from o2a_jax.nn.winograd import winograd_kernel

_transform = jax.jit(winograd_kernel, static_argnums=1)


def winograd_plan(
    model, variables: Mapping[str, Any], batch_sizes: Iterable[int], image_size: int
) -> dict[tuple[str, ...], int]:
    """{module path: tile} of every conv that runs as Winograd for any of `batch_sizes` at
    `image_size` x `image_size` inputs (the full forward, `train=False`). A conv that uses both
    tiles (different batch sizes) appears once per tile, as path + ("f2",) / ("f4",)."""
    base = {k: v for k, v in variables.items() if k != WINOGRAD_COLLECTION}
    plan: dict[tuple[str, ...], int] = {}
    for batch in batch_sizes:
        query = jax.ShapeDtypeStruct((int(batch), image_size, image_size, 3), jnp.float32)
        ref = jax.ShapeDtypeStruct((int(batch), image_size, image_size, 7), jnp.float32)

        def forward(v, q, r):
            _, state = model.apply(v, q, r, train=False, mutable=[WINOGRAD_COLLECTION])
            return state.get(WINOGRAD_COLLECTION, {})

        abstract = jax.eval_shape(forward, base, query, ref)
        for path in traverse_util.flatten_dict(abstract):
            plan[path] = int(path[-1][1:])
    return plan


def winograd_kernels(
    model, variables: Mapping[str, Any], batch_sizes: Iterable[int], image_size: int
) -> dict[str, Any]:
    """The "winograd" collection for `variables["params"]`: for each entry of `winograd_plan`,
    `winograd_kernel(kernel, tile)` (m + 2, m + 2, Cin, O) float32 of that conv's kernel."""
    params = traverse_util.flatten_dict(variables["params"])
    out = {}
    for path, tile in winograd_plan(model, variables, batch_sizes, image_size).items():
        kernel = params[(*path[:-1], "kernel")]
        out[path] = _transform(jnp.asarray(kernel, jnp.float32), tile)
    return traverse_util.unflatten_dict(out)


def with_winograd_kernels(
    model, variables: Mapping[str, Any], batch_sizes: Iterable[int], image_size: int
) -> dict[str, Any]:
    """`variables` plus the "winograd" collection of `winograd_kernels` (an empty collection
    is left out: small models, bfloat16 compute)."""
    out = {k: v for k, v in variables.items() if k != WINOGRAD_COLLECTION}
    kernels = winograd_kernels(model, variables, batch_sizes, image_size)
    if kernels:
        out[WINOGRAD_COLLECTION] = kernels
    return out
