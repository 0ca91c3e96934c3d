"""ADD, ADD-S (both nearest-neighbour directions) and ADD(S) (docs/evaluation.md §2), in metres.

Inputs: absolute object-to-camera poses (..., 4, 4) in metres for the estimate and the GT (equal
batch shapes), and one object's model points (N, 3) in metres, model frame, shared by the whole
batch (call once per object). Outputs: float64 numpy of the batch shape, metres.

* ADD    `mean_i ||T_est x_i - T_gt x_i||`.
* ADD-S  "gt_to_est" (BOP `adi`, [DEF]): `mean_i min_j ||T_gt x_i - T_est x_j||`;
         "est_to_gt" (official ADD(S)-0.1d): `mean_i min_j ||T_est x_i - T_gt x_j||`.
* ADD(S) ADD-S for symmetric objects (more than one symmetry, `symmetric_from_count`), else ADD.

Computation: a jitted JAX kernel, batched over pairs (`lax.map` with a vmapped batch) and, for
the nearest neighbour, over query points in chunks of exact pairwise differences (no
`|a|^2 + |b|^2 - 2ab` expansion, which loses precision), so one step holds at most
`chunk_elements` point pairs. In "default" mode both posed models are translated by minus the
translation of the target (nearest-neighbour) pose before the kernel (distances are unchanged),
so float32 errors scale with the object size, not the camera distance (float32 agrees with
float64 to ~1e-7 x size, tested at 1e-6; `precision="float64"` runs the kernel in float64).
In "official" mode poses and points are rounded to float16 and the transformed points are
rounded to float16 again, as the official ADD helper transforms in float16 (its exact float16
operation order is not specified; here `R x + t` is evaluated in `precision`, then rounded to
float32 and to float16, which can differ from other orders by one float16 ulp, <= 0.49 mm below
1 m, in a coordinate); distances are then taken in `precision`.
"""

from __future__ import annotations

from functools import partial
from typing import Literal, get_args

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry.pose import transform_points
from .arrays import DEFAULT_CHUNK_ELEMENTS, chunk, kernel_inputs, run_kernel
from .mode import MetricsMode, Precision, check_mode, round_float16

AddsDirection = Literal["gt_to_est", "est_to_gt"]
ADDS_DIRECTIONS: tuple[str, ...] = get_args(AddsDirection)


def symmetric_from_count(sym_count) -> bool:
    """The ADD(S) flag from a record's `sym_count`: True for more than one symmetry (EVAL. 2).

    Equivalent to `o2a_jax.geometry.symmetry.is_symmetric(model_info)`.
    """
    return int(np.asarray(sym_count)) > 1


def adds_01d_direction(mode: MetricsMode) -> AddsDirection:
    """ADD-S direction used by ADD(S)-0.1d: GT -> estimate ([DEF]) or estimate -> GT (official)."""
    return "gt_to_est" if check_mode(mode) == "default" else "est_to_gt"


def _posed(pose, points, half: bool):
    """`pose` (4, 4) applied to `points` (N, 3); rounded via float32 to float16 when `half`."""
    out = transform_points(pose, points)
    if not half:
        return out
    return out.astype(jnp.float32).astype(jnp.float16).astype(points.dtype)


@partial(jax.jit, static_argnames=("nearest", "half", "point_chunk", "pair_chunk"))
def _mean_distance_kernel(pose_q, pose_t, points, *, nearest, half, point_chunk, pair_chunk):
    """Per pair: mean over `pose_q`-posed points of the distance to the `pose_t`-posed points.

    pose_q, pose_t: (P, 4, 4); points: (N, 3). With `nearest` the distance is to the nearest
    target point (ADD-S), otherwise to the corresponding one (ADD). Returns (P,).
    """

    def one_pair(poses):
        queries = _posed(poses[0], points, half)
        targets = _posed(poses[1], points, half)
        if not nearest:
            return jnp.mean(jnp.linalg.norm(queries - targets, axis=-1))

        def nearest_sq(y):
            return jnp.min(jnp.sum(jnp.square(targets - y), axis=-1))

        sq = jax.lax.map(nearest_sq, queries, batch_size=point_chunk)
        return jnp.mean(jnp.sqrt(sq))

    return jax.lax.map(one_pair, (pose_q, pose_t), batch_size=pair_chunk)


def _mean_distance(
    pose_q, pose_t, points, *, nearest, mode, precision, chunk_elements
) -> np.ndarray:
    n = points.shape[0]
    if mode == "official":
        pose_q, pose_t, points = round_float16(pose_q), round_float16(pose_t), round_float16(points)
        half = True
    else:
        shift = pose_t[:, :3, 3].copy()
        pose_q, pose_t = pose_q.copy(), pose_t.copy()
        pose_q[:, :3, 3] -= shift
        pose_t[:, :3, 3] -= shift
        half = False
    pairs = pose_q.shape[0]
    if nearest:
        point_chunk = chunk(n, n, chunk_elements)
        pair_chunk = chunk(pairs, point_chunk * n, chunk_elements)
    else:
        point_chunk = 1
        pair_chunk = chunk(pairs, n, chunk_elements)
    return run_kernel(
        _mean_distance_kernel,
        (pose_q, pose_t, points),
        precision,
        nearest=nearest,
        half=half,
        point_chunk=point_chunk,
        pair_chunk=pair_chunk,
    )


def _pair_distance(
    pose_est, pose_gt, points, direction, *, nearest, mode, precision, chunk_elements
) -> np.ndarray:
    """ADD (`nearest` False) or ADD-S of checked inputs, float64 of the pose batch shape,
    metres; the queries are the GT-posed points for "gt_to_est", else the estimate-posed ones."""
    if direction not in ADDS_DIRECTIONS:
        raise ValueError(f"direction: expected one of {ADDS_DIRECTIONS}, got {direction!r}")
    est, gt, batch, points = kernel_inputs(pose_est, pose_gt, points, mode, chunk_elements)
    if est.shape[0] == 0:
        return np.zeros(batch)
    queries, targets = (gt, est) if direction == "gt_to_est" else (est, gt)
    out = _mean_distance(
        queries,
        targets,
        points,
        nearest=nearest,
        mode=mode,
        precision=precision,
        chunk_elements=chunk_elements,
    )
    return out.reshape(batch)


def add_error(
    pose_est,
    pose_gt,
    points,
    *,
    mode: MetricsMode = "default",
    precision: Precision = "float32",
    chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
) -> np.ndarray:
    """ADD (metres) of estimates `pose_est` against `pose_gt`, both (..., 4, 4), metres.

    Args:
      pose_est, pose_gt: object-to-camera poses, metres, equal batch shapes.
      points: (N, 3) model points, metres, model frame.
      mode: "default" ([DEF], float `precision`) or "official" (float16 point transform).
      precision: "float32" or "float64" arithmetic of the kernel.
      chunk_elements: the most point pairs one kernel step holds (memory bound).
    Returns:
      float64 numpy of the batch shape, metres.
    """
    options = dict(mode=mode, precision=precision, chunk_elements=chunk_elements)
    return _pair_distance(pose_est, pose_gt, points, "gt_to_est", nearest=False, **options)


def adds_error(
    pose_est,
    pose_gt,
    points,
    *,
    direction: AddsDirection = "gt_to_est",
    mode: MetricsMode = "default",
    precision: Precision = "float32",
    chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
) -> np.ndarray:
    """ADD-S / ADI (metres): mean nearest-neighbour distance between the two posed models.

    Args:
      pose_est, pose_gt: object-to-camera poses (..., 4, 4), metres, equal batch shapes.
      points: (N, 3) model points, metres, model frame.
      direction: "gt_to_est" (for each GT-posed point the closest estimate-posed point; BOP
        `adi`, One2Any's ADI-AUC) or "est_to_gt" (the official ADD(S)-0.1d helper).
      mode, precision, chunk_elements: as for `add_error`.
    Returns:
      float64 numpy of the batch shape, metres.
    """
    options = dict(mode=mode, precision=precision, chunk_elements=chunk_elements)
    return _pair_distance(pose_est, pose_gt, points, direction, nearest=True, **options)


def add_or_adds_error(
    pose_est,
    pose_gt,
    points,
    *,
    symmetric: bool,
    mode: MetricsMode = "default",
    precision: Precision = "float32",
    chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
) -> np.ndarray:
    """ADD(S) (metres): ADD-S if `symmetric` (see `symmetric_from_count`) else ADD.

    The ADD-S direction is `adds_01d_direction(mode)`: GT -> estimate in "default", estimate ->
    GT in "official" (the ADD(S)-0.1d helper of the official code).
    """
    kwargs = dict(mode=mode, precision=precision, chunk_elements=chunk_elements)
    if symmetric:
        return adds_error(pose_est, pose_gt, points, direction=adds_01d_direction(mode), **kwargs)
    return add_error(pose_est, pose_gt, points, **kwargs)
