"""The model's two inputs: the query RGB and the 7-channel reference condition."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp


def reference_condition(ref_rgb, ref_roc, ref_mask) -> jax.Array:
    """The reference input [RGB, ROC, mask] (B, H, W, 7) float32 (evaluation.md §8.4).

    ref_rgb (B, H, W, 3) in [0, 1]; ref_roc (B, H, W, 3) in [0, 1], 0 off-mask; ref_mask
    (B, H, W) bool.
    """
    mask = jnp.asarray(ref_mask).astype(jnp.float32)[..., None]
    return jnp.concatenate(
        [jnp.asarray(ref_rgb, jnp.float32), jnp.asarray(ref_roc, jnp.float32), mask], axis=-1
    )


def model_inputs(batch: Mapping[str, Any]) -> tuple[jax.Array, jax.Array]:
    """(query_rgb (B, H, W, 3) float32 in [0, 1], reference condition (B, H, W, 7)) of a pair
    batch (o2a_jax.data.record fields)."""
    cond = reference_condition(batch["ref_rgb"], batch["ref_roc"], batch["ref_mask"])
    return jnp.asarray(batch["query_rgb"], jnp.float32), cond


def dummy_inputs(batch: int, size: int) -> tuple[jax.Array, jax.Array]:
    """Zero (query_rgb, reference condition) of the model's input shapes, for init and
    eval_shape."""
    return jnp.zeros((batch, size, size, 3)), jnp.zeros((batch, size, size, 7))
