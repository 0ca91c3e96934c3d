"""Integer-factor upsampling of NHWC maps with torch `F.interpolate` semantics."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def upsample_nearest(x: jax.Array, factor: int = 2) -> jax.Array:
    """F.interpolate(mode='nearest', scale_factor=factor): (B, H, W, C) -> (B, fH, fW, C)."""
    return jnp.repeat(jnp.repeat(x, factor, axis=1), factor, axis=2)


def _linear_taps(size: int, factor: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source indices i0, i1 and weight of i1 for align_corners=False, as torch computes them."""
    dst = np.arange(size * factor, dtype=np.float32)
    src = (dst + np.float32(0.5)) * np.float32(1.0 / factor) - np.float32(0.5)
    src = np.maximum(src, np.float32(0.0))
    i0 = np.floor(src).astype(np.int32)
    i0 = np.minimum(i0, size - 1)
    i1 = np.minimum(i0 + 1, size - 1)
    lam = (src - i0.astype(np.float32)).astype(np.float32)
    return i0, i1, lam


def _lerp_axis(x: jax.Array, axis: int, factor: int) -> jax.Array:
    i0, i1, lam = _linear_taps(x.shape[axis], factor)
    shape = [1] * x.ndim
    shape[axis] = lam.size
    w1 = jnp.asarray(lam, x.dtype).reshape(shape)
    w0 = jnp.asarray(1.0 - lam, x.dtype).reshape(shape)
    return w0 * jnp.take(x, i0, axis=axis) + w1 * jnp.take(x, i1, axis=axis)


def upsample_bilinear(x: jax.Array, factor: int = 2) -> jax.Array:
    """F.interpolate(mode='bilinear', scale_factor=factor, align_corners=False) on NHWC."""
    return _lerp_axis(_lerp_axis(x, 1, factor), 2, factor)
