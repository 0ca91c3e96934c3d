"""Convolutions and Linear with PyTorch semantics, NHWC activations, Flax kernel layouts.

`Conv2d` mirrors `torch.nn.Conv2d` (symmetric integer padding, or explicit per-side padding such
as the VAE's (0, 1, 0, 1) pad before its stride-2 convs); `ConvTranspose2d` mirrors
`torch.nn.ConvTranspose2d` (padding, output_padding). Kernels are stored in Flax layout:
Conv2d `kernel` (kh, kw, in, out); ConvTranspose2d `kernel` (kh, kw, out, in) used with
`transpose_kernel=True`, which is the layout of the Flax "Convert PyTorch models" guide
(torch (in, out, kh, kw) transposed by (2, 3, 1, 0)); `Linear` `kernel` (in, out).

Precision policy: inputs and kernels are cast to `dtype` (the compute dtype, e.g. bfloat16),
products accumulate in float32 and the output is float32 (bias added in float32). So only the
operands of convolutions / matmuls are rounded to `dtype`; activations stay float32.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

Padding = int | tuple[tuple[int, int], tuple[int, int]]
_DIMS = ("NHWC", "HWIO", "NHWC")


def torch_uniform_init(fan_in: int):
    """U(-1/sqrt(fan_in), 1/sqrt(fan_in)): torch's default Conv/Linear init (kaiming a=sqrt(5))."""
    bound = 1.0 / math.sqrt(max(fan_in, 1))

    def init(key: jax.Array, shape: tuple[int, ...], dtype: Any = jnp.float32) -> jax.Array:
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def _pairs(padding: Padding) -> tuple[tuple[int, int], tuple[int, int]]:
    if isinstance(padding, int):
        return ((padding, padding), (padding, padding))
    return (tuple(padding[0]), tuple(padding[1]))


class Conv2d(nn.Module):
    """torch.nn.Conv2d on NHWC input: (B, H, W, Cin) -> (B, H', W', features).

    `padding` is an int (zero pad on every side, as torch's `padding=`) or explicit
    ((top, bottom), (left, right)) zero padding. Compute runs in `dtype`.
    """

    features: int
    kernel_size: int
    stride: int = 1
    padding: Padding = 0
    use_bias: bool = True
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cin = x.shape[-1]
        k = self.kernel_size
        fan_in = cin * k * k
        kernel = self.param(
            "kernel", torch_uniform_init(fan_in), (k, k, cin, self.features), self.param_dtype
        )
        y = lax.conv_general_dilated(
            x.astype(self.dtype),
            kernel.astype(self.dtype),
            window_strides=(self.stride, self.stride),
            padding=_pairs(self.padding),
            dimension_numbers=_DIMS,
            preferred_element_type=jnp.float32,
        )
        if self.use_bias:
            bias = self.param(
                "bias", torch_uniform_init(fan_in), (self.features,), self.param_dtype
            )
            y = y + bias.astype(jnp.float32)
        return y


class ConvTranspose2d(nn.Module):
    """torch.nn.ConvTranspose2d on NHWC input.

    Output side = (side - 1) * stride - 2 * padding + kernel_size + output_padding, as in torch.
    """

    features: int
    kernel_size: int
    stride: int = 1
    padding: int = 0
    output_padding: int = 0
    use_bias: bool = True
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cin = x.shape[-1]
        k = self.kernel_size
        # torch's fan_in for ConvTranspose2d weight (in, out, kh, kw) is out * kh * kw.
        fan_in = self.features * k * k
        kernel = self.param(
            "kernel", torch_uniform_init(fan_in), (k, k, self.features, cin), self.param_dtype
        )
        lo = k - 1 - self.padding
        hi = lo + self.output_padding
        y = lax.conv_transpose(
            x.astype(self.dtype),
            kernel.astype(self.dtype),
            strides=(self.stride, self.stride),
            padding=((lo, hi), (lo, hi)),
            dimension_numbers=_DIMS,
            transpose_kernel=True,
        )
        if self.use_bias:
            bias = self.param(
                "bias", torch_uniform_init(fan_in), (self.features,), self.param_dtype
            )
            y = y + bias.astype(jnp.float32)
        return y


class Linear(nn.Module):
    """torch.nn.Linear on the last axis: (..., in) -> (..., features); kernel (in, features)."""

    features: int
    use_bias: bool = True
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        fan_in = x.shape[-1]
        kernel = self.param(
            "kernel", torch_uniform_init(fan_in), (fan_in, self.features), self.param_dtype
        )
        y = lax.dot_general(
            x.astype(self.dtype),
            kernel.astype(self.dtype),
            (((x.ndim - 1,), (0,)), ((), ())),
            preferred_element_type=jnp.float32,
        )
        if self.use_bias:
            bias = self.param(
                "bias", torch_uniform_init(fan_in), (self.features,), self.param_dtype
            )
            y = y + bias.astype(jnp.float32)
        return y
