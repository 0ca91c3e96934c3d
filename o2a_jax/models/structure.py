"""One2Any variable structure without compiling: abstract shapes, module types, host init.

`model_structure(config)` traces `init` under `jax.eval_shape` (nothing allocated, nothing
compiled) and records the Flax module type owning each variable. `host_init(config, seed)`
fills that structure with numpy draws from the same distributions as the modules' own
initialisers (each Conv2d / ConvTranspose2d / Linear's `weight_init`: torch's default
U(+-1/sqrt(fan_in)) kernels and biases, or the official heads' normal / truncated normal with
zero bias; unit/zero norms and LayerScales, zero DINOv2 class token and position table,
zero-mean unit-variance BatchNorm statistics); unlike a jitted
`model.init` it needs no XLA compilation, which dominates init time on CPU.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from o2a_jax.models.config import ModelConfig
from o2a_jax.models.dinov2 import DINOv2, LayerScale
from o2a_jax.models.inputs import dummy_inputs
from o2a_jax.models.one2any import One2Any
from o2a_jax.nn.conv import Conv2d, ConvTranspose2d, Linear
from o2a_jax.nn.init import WeightInit
from o2a_jax.nn.norm import BatchNorm, GroupNorm, LayerNorm

SEP = "/"
VARIABLE_MODULES = (
    Conv2d, ConvTranspose2d, Linear, GroupNorm, LayerNorm, BatchNorm, LayerScale, DINOv2
)  # fmt: skip


def model_structure(config: ModelConfig) -> tuple[dict[str, jax.ShapeDtypeStruct], dict[str, type]]:
    """({"collection/module/path/leaf": ShapeDtypeStruct}, {"module/path": module type}).

    Every variable of One2Any belongs to one of VARIABLE_MODULES.
    """
    leaves, types, _ = _structure(config)
    return leaves, types


def abstract_variables(model: nn.Module, image_size: int) -> dict[str, Any]:
    """ShapeDtypeStructs {"params", "batch_stats" ({} when none)} of `model` (One2Any or a
    module with its call signature) initialised on `image_size` crops; nothing is computed."""
    shapes = jax.eval_shape(
        lambda rng: model.init(rng, *dummy_inputs(1, image_size), train=False),
        jax.random.key(0),
    )
    return {"params": shapes["params"], "batch_stats": shapes.get("batch_stats", {})}


def weight_inits(config: ModelConfig) -> dict[str, WeightInit]:
    """{"module/path": WeightInit} of every Conv2d, ConvTranspose2d and Linear of One2Any."""
    return _structure(config)[2]


@functools.lru_cache(maxsize=8)
def _structure(config: ModelConfig):
    types: dict[str, type] = {}
    inits: dict[str, WeightInit] = {}

    def record(next_fun, args, kwargs, context):
        mod = context.module
        if context.method_name == "__call__" and isinstance(mod, VARIABLE_MODULES):
            types[SEP.join(mod.path)] = type(mod)
            if isinstance(mod, (Conv2d, ConvTranspose2d, Linear)):
                inits[SEP.join(mod.path)] = mod.weight_init
        return next_fun(*args, **kwargs)

    model = One2Any(config)
    q = jax.ShapeDtypeStruct((1, 64, 64, 3), jnp.float32)
    r = jax.ShapeDtypeStruct((1, 64, 64, 7), jnp.float32)

    def init(q, r):
        with nn.intercept_methods(record):
            return model.init(jax.random.key(0), q, r, train=False)

    abstract = jax.eval_shape(init, q, r)
    leaves = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(abstract)[0]:
        leaves[SEP.join(str(p.key) for p in path)] = leaf
    return leaves, types, inits


def _fan_in(mtype: type, kernel_shape: tuple[int, ...]) -> int:
    if mtype is Linear:
        return kernel_shape[0]
    kh, kw, a, _ = kernel_shape
    # Conv2d kernel (kh, kw, in, out); ConvTranspose2d (kh, kw, out, in) with torch fan_in out*k*k.
    return kh * kw * a


def host_init(
    config: ModelConfig, seed: int = 0, *, convert: Callable[[np.ndarray], Any] | None = None
) -> dict[str, dict]:
    """Random One2Any variables {"params", "batch_stats"} as numpy arrays, no compilation.

    `convert` (e.g. `jnp.asarray`) is applied to each leaf as soon as it is drawn, so a
    full-size model never holds a host copy and a device copy of every leaf at once.
    """
    leaves, types, inits = _structure(config)
    rng = np.random.default_rng(seed)
    out: dict[str, dict] = {}
    for path, spec in leaves.items():
        collection, *module, leaf = path.split(SEP)
        mtype = types[SEP.join(module)]
        shape = tuple(spec.shape)
        if leaf in ("kernel", "bias") and mtype in (Conv2d, ConvTranspose2d, Linear):
            kshape = tuple(leaves[SEP.join(["params", *module, "kernel"])].shape)
            draw = inits[SEP.join(module)].draw
            value = draw(rng, leaf, shape, _fan_in(mtype, kshape))
        elif leaf in ("scale", "var"):
            value = np.ones(shape)
        else:
            value = np.zeros(shape)
        node = out
        for p in (collection, *module):
            node = node.setdefault(p, {})
        value = value.astype(spec.dtype)
        node[leaf] = convert(value) if convert is not None else value
    return out
