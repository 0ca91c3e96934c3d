"""The model's two inputs: the query (RGB, or its precomputed VAE latent) and the 7-channel
reference condition."""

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


QUERY_LATENT = "query_latent"
"""The field of a latent pair record / batch holding the query's VAE latent in place of
`query_rgb` (`data.query_input = "latents"`; o2a_jax.data.record imports it from here, as the
model may not import the data package)."""


def model_inputs(batch: Mapping[str, Any]) -> tuple[jax.Array, jax.Array]:
    """(query, reference condition (B, H, W, 7)) of a pair batch (o2a_jax.data.record fields).

    The query is `batch["query_latent"]` (B, H/8, W/8, C) float32 when the batch has that
    field, else `batch["query_rgb"]` (B, H, W, 3) float32 in [0, 1]; `query_options(batch)`
    tells the model which. The choice is made from the batch's structure, never its values.
    """
    cond = reference_condition(batch["ref_rgb"], batch["ref_roc"], batch["ref_mask"])
    name = QUERY_LATENT if QUERY_LATENT in batch else "query_rgb"
    return jnp.asarray(batch[name], jnp.float32), cond


def query_options(batch: Mapping[str, Any]) -> dict[str, bool]:
    """Keyword arguments of `One2Any.__call__` for `model_inputs(batch)`:
    {"query_is_latent": True} for a batch with a query latent, {} otherwise (so modules with
    the plain `(query_rgb, ref_cond, train=...)` signature keep working on RGB batches)."""
    return {"query_is_latent": True} if QUERY_LATENT in batch else {}


def dummy_inputs(batch: int, size: int) -> tuple[jax.Array, jax.Array]:
    """Zero (query_rgb, reference condition) of the model's input shapes, for init and
    eval_shape."""
    return jnp.zeros((batch, size, size, 3)), jnp.zeros((batch, size, size, 7))
