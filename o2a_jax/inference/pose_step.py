"""The jitted per-batch pose step: predicted ROC map -> points -> solver -> absolute pose.

Per batch (one `jax.jit` call, fixed shapes):

    roc  = clip(predictor(variables, batch), 0, 1)                      (B, H, W, 3)
    P^   = S^-1 (roc - 0.5)  at the query mask pixels                   reference camera frame
    T^_rel, inlier_ratio, solved = solver(P^ -> query_points)           (evaluation.md §1.2, 8.6)
    T^_q = T^_rel T_ref                                                 absolute query pose (1.3)

A query with fewer than `min_points` mask pixels, or whose solve fails, is *invalid*: its
relative pose is the identity (the official fallback, so its prediction is `T_ref`). Run by
`inference.session`, the batched session of the API and of evaluation.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from ..geometry.pose import compose
from ..geometry.roc import ROC_MARGIN, roc_to_points
from .predictors import Predictor

# solver(source (B, N, 3), target (B, N, 3), mask (B, N) bool, key, scale_reference (B,) m) ->
#   (pose (B, 4, 4) source -> target, inlier_ratio (B,), solved (B,) bool); traceable
# (`o2a_jax.inference.solver.make_solver`).
Solver = Callable[[Any, Any, Any, Any, Any], tuple[Any, Any, Any]]

MIN_SOLVER_POINTS = 5
"""Official rule (docs/evaluation.md §8.6): fewer correspondences than this cannot be solved."""


def make_pose_step(predictor: Predictor, solver: Solver, *, min_points: int = MIN_SOLVER_POINTS):
    """The jitted per-batch function `step(variables, batch, key) -> dict of arrays`.

    Cached on (predictor, solver, min_points): the same inputs return the same jitted function,
    so its compiled executables are reused (e.g. by several estimators of one model).

    batch: pair-record fields with a leading batch axis (jax or numpy arrays).
    Returns {"pred_roc" (B, H, W, 3), "pred_rel_pose" (B, 4, 4), "pred_pose" (B, 4, 4),
    "inlier_ratio" (B,), "num_points" (B,) int32, "valid" (B,) bool}.
    """
    if min_points < 1:
        raise ValueError(f"min_points: expected >= 1, got {min_points}")
    return _pose_step(predictor, solver, int(min_points))


@functools.cache
def _pose_step(predictor: Predictor, solver: Solver, min_points: int):
    @jax.jit
    def step(variables, batch, key):
        roc = jnp.clip(jnp.asarray(predictor(variables, batch), jnp.float32), 0.0, 1.0)
        scale = jnp.asarray(batch["roc_scale"], jnp.float32)
        source = roc_to_points(roc, scale)
        target = jnp.asarray(batch["query_points"], jnp.float32)
        mask = jnp.asarray(batch["query_mask"])
        b = roc.shape[0]
        size = 1.0 / (ROC_MARGIN * scale[:, 0, 0])  # the reference's largest extent, m
        pose, inlier_ratio, solved = solver(
            source.reshape(b, -1, 3), target.reshape(b, -1, 3), mask.reshape(b, -1), key, size
        )
        num_points = mask.reshape(b, -1).sum(axis=1).astype(jnp.int32)
        valid = solved & (num_points >= min_points) & jnp.all(jnp.isfinite(pose), axis=(1, 2))
        rel = jnp.where(valid[:, None, None], pose, jnp.eye(4, dtype=pose.dtype))
        ref_pose = jnp.asarray(batch["ref_pose"], rel.dtype)
        return {
            "pred_roc": roc,
            "pred_rel_pose": rel,
            "pred_pose": compose(rel, ref_pose),
            "inlier_ratio": jnp.where(valid, inlier_ratio, 0.0),
            "num_points": num_points,
            "valid": valid,
        }

    return step
