"""Multi-head attention on token sequences via `jax.nn.dot_product_attention`.

Heads are split from the channel axis as torch's `rearrange('b n (h d) -> b h n d')`: channel
index = head * dim_head + d. Softmax and logits are float32 (jax promotes bf16 logits to f32).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def multi_head_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    num_heads: int,
    *,
    implementation: str | None = None,
) -> jax.Array:
    """softmax(q k^T / sqrt(dim_head)) v per head.

    q: (B, T, C); k, v: (B, S, C) with C = num_heads * dim_head. Returns (B, T, C) in q's dtype.
    `implementation`: None (let jax choose), "xla" or "cudnn".
    """
    b, t, c = q.shape
    if c % num_heads:
        raise ValueError(f"attention: channels {c} not divisible by {num_heads} heads")
    d = c // num_heads

    def split(x: jax.Array) -> jax.Array:
        return x.reshape(x.shape[0], x.shape[1], num_heads, d)

    out = jax.nn.dot_product_attention(
        split(q), split(k), split(v), scale=d**-0.5, implementation=implementation
    )
    return out.reshape(b, t, c).astype(q.dtype)


def geglu(x: jax.Array) -> jax.Array:
    """GEGLU: split the last axis into [value, gate] (that order) -> value * gelu_erf(gate)."""
    value, gate = jnp.split(x, 2, axis=-1)
    return value * jax.nn.gelu(gate, approximate=False)
