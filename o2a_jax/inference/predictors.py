"""ROC predictors for the evaluation hot path: the model, or an injected stand-in (the oracle).

A *predictor* is a pure function `predict(variables, batch) -> roc` that JAX can trace:
`variables` is a pytree (the model's {"params", "batch_stats"}, or None), `batch` a mapping of
pair-record fields with a leading batch axis (`o2a_jax.data.record`), `roc` the predicted query
ROC map (B, H, W, 3), any float dtype (the pose step casts it to float32 and clips it to [0, 1],
whatever the predictor).
Variables are an argument, not a closure, so `jit` does not embed the weights as constants.

The model predictor factories are cached on the (hashable, config-equal) module, so equal models
get the same predictor object and `pose_step.make_pose_step` can reuse its compiled step.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp

from ..models.inputs import reference_condition

Predictor = Callable[[Any, Mapping[str, Any]], Any]


def oracle_predictor(variables, batch):
    """The ground-truth query ROC (`query_roc`): the full pipeline with a perfect network."""
    del variables
    return jnp.asarray(batch["query_roc"], jnp.float32)


@functools.cache
def model_predictor(model) -> Predictor:
    """Predictor running `model` (a One2Any-like Linen module) in inference mode.

    The module is called as `model.apply(variables, query_rgb, ref_cond, train=False)` and must
    return a mapping with "pred_nocs" (B, H, W, 3).
    """

    def predict(variables, batch):
        ref_cond = reference_condition(batch["ref_rgb"], batch["ref_roc"], batch["ref_mask"])
        out = model.apply(
            variables, jnp.asarray(batch["query_rgb"], jnp.float32), ref_cond, train=False
        )
        return out["pred_nocs"]

    return predict


@functools.cache
def model_tokens_predictor(model) -> Predictor:
    """Predictor reading precomputed reference tokens from `batch["ref_tokens"]` (1, N, C).

    The tokens (`encode_reference` of the reference condition) are broadcast to the batch and
    fed to `predict_from_tokens` (tracking: the reference is encoded once per sequence).
    """

    def predict(variables, batch):
        query = jnp.asarray(batch["query_rgb"], jnp.float32)
        tokens = jnp.asarray(batch["ref_tokens"])
        tokens = jnp.broadcast_to(tokens, (query.shape[0],) + tokens.shape[1:])
        out = model.apply(variables, query, tokens, train=False, method="predict_from_tokens")
        return out["pred_nocs"]

    return predict


@functools.cache
def reference_encoder(model):
    """Jitted `encode(variables, ref_cond (B, H, W, 7)) -> tokens (B, N, C)` of `model`."""
    return jax.jit(lambda variables, cond: model.apply(variables, cond, method="encode_reference"))
