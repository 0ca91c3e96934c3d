"""One module's numerics, stated once: base modules with the dtype fields, and layer factories.

A model module derives from `DtypeModule` (keyword-only `dtype`, compute, and `param_dtype`,
storage; float32 by default) or `ConvPolicyModule` (also `conv_policy`, the convolution
algorithm choice), and builds its layers through `self.layers`, a `Layers` whose factories pass
those fields on: `self.layers.conv(64, 3, padding=1, name="conv1")` is
`Conv2d(64, 3, padding=1, dtype=..., param_dtype=..., conv_policy=..., name="conv1")`. An
explicit keyword wins (a float32 head: `dtype=jnp.float32`). Norms get `param_dtype` only: they
compute in float32 (o2a_jax.nn.norm).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from o2a_jax.nn.conv import Conv2d, ConvTranspose2d, Linear
from o2a_jax.nn.kernel_policy import ConvPolicy
from o2a_jax.nn.norm import BatchNorm, GroupNorm, LayerNorm


@dataclass(frozen=True)
class Layers:
    """Factories of the o2a_jax.nn layers with one module's dtype, param_dtype, conv_policy."""

    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    conv_policy: ConvPolicy = ConvPolicy()

    @property
    def dtypes(self) -> dict[str, Any]:
        """`dtype` and `param_dtype` as keywords (for a DtypeModule child)."""
        return {"dtype": self.dtype, "param_dtype": self.param_dtype}

    @property
    def numerics(self) -> dict[str, Any]:
        """`dtypes` and `conv_policy` as keywords (for a ConvPolicyModule child)."""
        return {**self.dtypes, "conv_policy": self.conv_policy}

    def conv(self, *args: Any, **kwargs: Any) -> Conv2d:
        return Conv2d(*args, **{**self.numerics, **kwargs})

    def conv_transpose(self, *args: Any, **kwargs: Any) -> ConvTranspose2d:
        return ConvTranspose2d(*args, **{**self.dtypes, **kwargs})

    def linear(self, *args: Any, **kwargs: Any) -> Linear:
        return Linear(*args, **{**self.dtypes, **kwargs})

    def group_norm(self, *args: Any, **kwargs: Any) -> GroupNorm:
        return GroupNorm(*args, param_dtype=self.param_dtype, **kwargs)

    def layer_norm(self, *args: Any, **kwargs: Any) -> LayerNorm:
        return LayerNorm(*args, param_dtype=self.param_dtype, **kwargs)

    def batch_norm(self, *args: Any, **kwargs: Any) -> BatchNorm:
        return BatchNorm(*args, param_dtype=self.param_dtype, **kwargs)


class DtypeModule(nn.Module):
    """A module whose layers compute in `dtype` and store parameters in `param_dtype`."""

    _: dataclasses.KW_ONLY
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @property
    def layers(self) -> Layers:
        return Layers(self.dtype, self.param_dtype)


class ConvPolicyModule(DtypeModule):
    """A DtypeModule whose convolutions run by `conv_policy` (o2a_jax.nn.kernel_policy)."""

    _: dataclasses.KW_ONLY
    conv_policy: ConvPolicy = ConvPolicy()

    @property
    def layers(self) -> Layers:
        return Layers(self.dtype, self.param_dtype, self.conv_policy)
