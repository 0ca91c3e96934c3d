"""Normalisation layers with PyTorch semantics and explicit epsilons, computed in float32.

All statistics use the two-pass (mean, then mean of squared deviations) variance in float32
whatever the input dtype; the affine step runs in float32 and the output takes the input's
dtype (the model's `ModelConfig.activation_dtype`). Parameters: `scale` (torch `weight`) and
`bias`; BatchNorm keeps `mean` and `var` in the `batch_stats` collection.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp


def _affine(y: jax.Array, mod: nn.Module, features: int) -> jax.Array:
    scale = mod.param("scale", nn.initializers.ones, (features,), mod.param_dtype)
    bias = mod.param("bias", nn.initializers.zeros, (features,), mod.param_dtype)
    return y * scale.astype(jnp.float32) + bias.astype(jnp.float32)


class GroupNorm(nn.Module):
    """torch.nn.GroupNorm(num_groups, C, eps) on NHWC input (B, H, W, C) (or (B, N, C)).

    Statistics per (image, group) over every position and the group's C / num_groups
    channels. Each pass sums over the positions per channel first ((B, ..., C) -> (B, C)) and
    then over the group's channels: faster on XLA:CPU than one reduction over the grouped
    (B, H, W, G, C/G) view, and the shorter float32 sums are closer to float64
    (benchmarks/README.md, "Figures behind library choices").
    """

    num_groups: int
    epsilon: float
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        if c % self.num_groups:
            raise ValueError(f"GroupNorm: channels {c} not divisible by {self.num_groups} groups")
        xf = x.astype(jnp.float32)
        positions = tuple(range(1, x.ndim - 1))
        per_group = c // self.num_groups
        count = per_group * (xf.size // (x.shape[0] * c))

        def group_mean(v: jax.Array) -> jax.Array:
            """(B, ..., C) -> (B, 1, ..., 1, C): the mean over v's (image, group), per channel."""
            per_channel = jnp.sum(v, axis=positions)  # (B, C)
            groups = jnp.sum(per_channel.reshape(-1, self.num_groups, per_group), axis=-1)
            means = jnp.repeat(groups / count, per_group, axis=1)  # (B, C)
            return means.reshape(x.shape[0], *(1,) * len(positions), c)

        centred = xf - group_mean(xf)
        inv_std = jax.lax.rsqrt(group_mean(jnp.square(centred)) + self.epsilon)
        scale = self.param("scale", nn.initializers.ones, (c,), self.param_dtype)
        bias = self.param("bias", nn.initializers.zeros, (c,), self.param_dtype)
        y = centred * (inv_std * scale.astype(jnp.float32)) + bias.astype(jnp.float32)
        return y.astype(x.dtype)


class LayerNorm(nn.Module):
    """torch.nn.LayerNorm(C, eps) over the last axis."""

    epsilon: float = 1e-5
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        xf = x.astype(jnp.float32)
        mean = jnp.mean(xf, axis=-1, keepdims=True)
        var = jnp.mean(jnp.square(xf - mean), axis=-1, keepdims=True)
        y = (xf - mean) * jax.lax.rsqrt(var + self.epsilon)
        return _affine(y, self, x.shape[-1]).astype(x.dtype)


class BatchNorm(nn.Module):
    """torch.nn.BatchNorm2d (momentum 0.1, eps 1e-5) on NHWC input.

    `train=False`: normalise with the running statistics. `train=True`: normalise with the batch
    mean and biased batch variance over (B, H, W) and, outside `init`, update the running
    statistics as torch does: mean <- 0.9 mean + 0.1 batch_mean, var <- 0.9 var + 0.1 unbiased
    batch variance (n / (n - 1) correction). `momentum` here is torch's (weight of the new batch).
    With `axis_name` (inside shard_map/pmap) the batch statistics pool over that mapped axis
    (SyncBatchNorm; every device's batch has the same size).
    """

    momentum: float = 0.1
    epsilon: float = 1e-5
    param_dtype: Any = jnp.float32
    axis_name: str | None = None

    @nn.compact
    def __call__(self, x: jax.Array, *, train: bool) -> jax.Array:
        c = x.shape[-1]
        ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((c,), jnp.float32))
        ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((c,), jnp.float32))
        xf = x.astype(jnp.float32)
        if train:
            axes = tuple(range(x.ndim - 1))
            pooled = self.axis_name is not None and not self.is_initializing()
            mean = jnp.mean(xf, axis=axes)
            if pooled:  # equal per-device batches: the mean of means is the global mean
                mean = jax.lax.pmean(mean, self.axis_name)
            var = jnp.mean(jnp.square(xf - mean), axis=axes)
            if pooled:
                var = jax.lax.pmean(var, self.axis_name)
            if not self.is_initializing():
                n = xf.size // c
                if pooled:
                    n = n * jax.lax.psum(1, self.axis_name)
                unbiased = var * (n / max(n - 1, 1))
                m = self.momentum
                ra_mean.value = (1 - m) * ra_mean.value + m * mean
                ra_var.value = (1 - m) * ra_var.value + m * unbiased
        else:
            mean, var = ra_mean.value, ra_var.value
        y = (xf - mean) * jax.lax.rsqrt(var + self.epsilon)
        return _affine(y, self, c).astype(x.dtype)
