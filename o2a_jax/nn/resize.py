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


def _static_take(x: jax.Array, index: np.ndarray, axis: int) -> jax.Array:
    """`jnp.take(x, index, axis)` for a static index array, as concatenated static slices (one
    per run of consecutive indices): no gather, whose TPU lowering is a loop and whose
    gradient is a scatter-add."""
    runs, start = [], 0
    for k in range(1, index.size + 1):
        if k == index.size or index[k] != index[k - 1] + 1:
            lo = int(index[start])
            runs.append(jax.lax.slice_in_dim(x, lo, lo + k - start, axis=axis))
            start = k
    return runs[0] if len(runs) == 1 else jnp.concatenate(runs, axis=axis)


def _lerp_axis(x: jax.Array, axis: int, factor: int) -> jax.Array:
    """Linear x`factor` along `axis`: output phase p (positions p, p + factor, ...) blends two
    near-contiguous runs of input rows, so each phase is a few slices; the phases interleave by
    stack + reshape. Same operands and arithmetic as `w0 * take(x, i0) + w1 * take(x, i1)`."""
    i0, i1, lam = _linear_taps(x.shape[axis], factor)
    phases = []
    for p in range(factor):
        shape = [1] * x.ndim
        shape[axis] = lam[p::factor].size
        w1 = jnp.asarray(lam[p::factor], x.dtype).reshape(shape)
        w0 = jnp.asarray(1.0 - lam[p::factor], x.dtype).reshape(shape)
        a = _static_take(x, i0[p::factor], axis)
        b = _static_take(x, i1[p::factor], axis)
        phases.append(w0 * a + w1 * b)
    out = jnp.stack(phases, axis=axis + 1)
    new_shape = list(x.shape)
    new_shape[axis] *= factor
    return out.reshape(new_shape)


def upsample_bilinear(x: jax.Array, factor: int = 2) -> jax.Array:
    """F.interpolate(mode='bilinear', scale_factor=factor, align_corners=False) on NHWC."""
    return _lerp_axis(_lerp_axis(x, 1, factor), 2, factor)
