"""Deterministic sinusoidal tables: the ldm timestep embedding and the ROE positional table."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np


def timestep_embedding(timesteps: jax.Array, dim: int, max_period: float = 10000.0) -> jax.Array:
    """ldm `timestep_embedding` (repeat_only=False): (B,) -> (B, dim) float32.

    half = dim // 2 frequencies f_i = exp(-ln(max_period) * i / half); output [cos(t f), sin(t f)],
    zero-padded by one column when dim is odd.
    """
    half = dim // 2
    freqs = np.exp(
        np.float32(-math.log(max_period)) * np.arange(half, dtype=np.float32) / np.float32(half)
    ).astype(np.float32)
    args = timesteps.astype(jnp.float32)[:, None] * jnp.asarray(freqs)[None]
    emb = jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)
    if dim % 2:
        emb = jnp.concatenate([emb, jnp.zeros_like(emb[:, :1])], axis=-1)
    return emb


def _frequencies(d_model: int) -> np.ndarray:
    """w_i = exp(2i * -ln(10000) / d_model), i < d_model / 2, evaluated in float32 like torch."""
    return np.exp(
        np.arange(0, d_model, 2, dtype=np.float32) * np.float32(-math.log(10000.0) / d_model)
    ).astype(np.float32)


def sinusoidal_position_table(max_len: int, d_model: int) -> np.ndarray:
    """Transformer positional table (max_len, d_model) float32 as the official PositionalEncoding.

    pe[p, 2i] = sin(p * w_i), pe[p, 2i + 1] = cos(p * w_i), w_i = exp(2i * -ln(10000) / d_model),
    evaluated in float32 like torch.
    """
    if d_model % 2:
        raise ValueError(f"positional table: d_model must be even, got {d_model}")
    position = np.arange(max_len, dtype=np.float32)[:, None]
    div = _frequencies(d_model)
    pe = np.zeros((max_len, d_model), np.float32)
    pe[:, 0::2] = np.sin(position * div)
    pe[:, 1::2] = np.cos(position * div)
    return pe


def position_table_tolerance(max_len: int, d_model: int) -> np.ndarray:
    """Per-entry bound (max_len, d_model) on |table - table'| for two float32 evaluations of
    `sinusoidal_position_table` whose exp, sin and cos are each faithfully rounded (error
    < 1 ulp) but may round differently (numpy's and torch's do):
    the frequencies w_i may differ by 2 ulp(w_i), so the product p * w_i by p * 2 ulp(w_i)
    plus the rounding of the product (ulp(p w_i)), and sin / cos (slope <= 1) by that plus
    2 ulp of a value <= 1 (2 * 2^-24). For the official (400, 768) table the bound reaches
    ~7e-5 at p = 399, where torch's and numpy's tables differ by 6.1e-5.
    """
    if d_model % 2:
        raise ValueError(f"positional table: d_model must be even, got {d_model}")
    position = np.arange(max_len, dtype=np.float64)[:, None]
    div = _frequencies(d_model)
    arg = (position * div.astype(np.float64)).astype(np.float32)
    arg_error = position * 2.0 * np.spacing(div).astype(np.float64) + np.spacing(arg)
    bound = arg_error + 2.0 * 2.0**-24
    return np.repeat(bound, 2, axis=1)
