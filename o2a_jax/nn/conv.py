"""Convolutions and Linear with PyTorch semantics, NHWC activations, Flax kernel layouts.

`Conv2d` mirrors `torch.nn.Conv2d` (symmetric integer padding, or explicit per-side padding such
as the VAE's (0, 1, 0, 1) pad before its stride-2 convs); `ConvTranspose2d` mirrors
`torch.nn.ConvTranspose2d` (padding, output_padding). Kernels are stored in Flax layout:
Conv2d `kernel` (kh, kw, in, out); ConvTranspose2d `kernel` (kh, kw, out, in) used with
`transpose_kernel=True`, which is the layout of the Flax "Convert PyTorch models" guide
(torch (in, out, kh, kw) transposed by (2, 3, 1, 0)); `Linear` `kernel` (in, out).

Speed on XLA:CPU: a k x k convolution with at most `IM2COL_MAX_ROWS` output pixels in the
whole batch (B * H' * W'; at 192 x 192 input the UNet's 6 x 6 and 3 x 3 levels, and its 12 x 12
level at batch 1) runs as an explicit im2col (k * k shifted slices concatenated on the channel
axis) followed by one matmul, which XLA:CPU executes 1.1-4x faster than its convolution kernel
at these shapes (few pixels, many channels: the cost is streaming the kernel); larger outputs
use `lax.conv_general_dilated`, which is faster there. Both sum the same products in float32
(only the summation order differs).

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
IM2COL_MAX_ROWS = 256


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


def _im2col_conv(
    x: jax.Array,
    kernel: jax.Array,
    stride: int,
    padding: tuple[tuple[int, int], tuple[int, int]],
) -> jax.Array:
    """Cross-correlation as im2col + matmul: x (B, H, W, Cin), kernel (k, k, Cin, O) -> float32.

    Patch channels are ordered (kh, kw, Cin), matching `kernel.reshape(k * k * Cin, O)`.
    """
    k = kernel.shape[0]
    xp = jnp.pad(x, ((0, 0), padding[0], padding[1], (0, 0)))
    b, hp, wp, cin = xp.shape
    ho, wo = (hp - k) // stride + 1, (wp - k) // stride + 1
    taps = [
        lax.slice(
            xp,
            (0, i, j, 0),
            (b, i + stride * (ho - 1) + 1, j + stride * (wo - 1) + 1, cin),
            (1, stride, stride, 1),
        )
        for i in range(k)
        for j in range(k)
    ]
    return lax.dot_general(
        jnp.concatenate(taps, axis=-1),
        kernel.reshape(k * k * cin, kernel.shape[-1]),
        (((3,), (0,)), ((), ())),
        preferred_element_type=jnp.float32,
    )


def conv2d_nhwc(
    x: jax.Array,
    kernel: jax.Array,
    stride: int,
    padding: tuple[tuple[int, int], tuple[int, int]],
) -> jax.Array:
    """Zero-padded cross-correlation, x (B, H, W, Cin) NHWC, kernel (k, k, Cin, O) HWIO.

    Returns (B, H', W', O) float32 (products accumulated in float32). Picks im2col + matmul when
    B * H' * W' <= IM2COL_MAX_ROWS, else XLA's convolution (module docstring).
    """
    k = kernel.shape[0]
    h = x.shape[1] + sum(padding[0])
    w = x.shape[2] + sum(padding[1])
    rows = x.shape[0] * ((h - k) // stride + 1) * ((w - k) // stride + 1)
    if k > 1 and rows <= IM2COL_MAX_ROWS:
        return _im2col_conv(x, kernel, stride, padding)
    return lax.conv_general_dilated(
        x,
        kernel,
        window_strides=(stride, stride),
        padding=padding,
        dimension_numbers=_DIMS,
        preferred_element_type=jnp.float32,
    )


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
        y = conv2d_nhwc(
            x.astype(self.dtype), kernel.astype(self.dtype), self.stride, _pairs(self.padding)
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
