"""Symmetry-aware masked smooth-L1 loss on the query ROC map (docs/evaluation.md §8.5), in metres.

For each sample the target is chosen, without gradient, among 1 + S candidates:

* candidate 0: the stored ground-truth query ROC (`query_roc`, already clipped/filtered by the
  data pipeline);
* candidate k = 1..S: the ROC of the symmetric-equivalent pose. With `P_k` the k-th model-frame
  symmetry (metres, like every pose here; the official code's millimetre offsets are not
  reproduced) the equivalent relative pose is `T_k = T_rel T_ref P_k inv(T_ref)` and the target
  is `S inv(T_k) x_q + 0.5` for the query points `x_q` (not clipped). Entries of the padded
  symmetry set at index >= `sym_count` are ignored. The inverses are general (affine), so a
  scale carried by the poses (FoundationPose-layout data) cancels as in `relative_pose`.

The candidate with the smallest per-sample loss wins (ties go to the lower index, so the stored
map wins when all agree). Because the per-sample mean has the same denominator for every
candidate of one sample, the argmin is taken on per-sample sums.

The batch loss is the sum of `smooth_l1(pred - target)` over the 3 channels of all masked query
pixels divided by their number (samples with more pixels weigh more). `roc_loss_terms` returns the
(sum, count) pair so a data-parallel step can form `psum(sum) / psum(count)`.

Everything is vectorised over the batch; the candidates are evaluated `CANDIDATE_CHUNK` at a time
(one `lax.map` step each), so the loss's memory is bounded by that chunk, not by the size of the
symmetry set (T-LESS objects need 126 candidates at step 0.05).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from o2a_jax.geometry.pose import compose, invert_affine
from o2a_jax.geometry.roc import points_to_roc

SMOOTH_L1_BETA = 0.1
"""The official smooth-L1 transition point (ROC units)."""

CANDIDATE_CHUNK = 16
"""Symmetry candidates whose ROC maps are materialised at once ((B, chunk, H, W, 3) float32)."""

LOSS_FIELDS = (
    "query_mask",
    "query_points",
    "query_roc",
    "roc_scale",
    "rel_pose",
    "ref_pose",
    "sym_transforms",
    "sym_count",
)
"""Pair-record fields (o2a_jax.data.record) the loss reads."""


def smooth_l1(x: jax.Array, beta: float = SMOOTH_L1_BETA) -> jax.Array:
    """Elementwise smooth L1: `0.5 x^2 / beta` if `|x| < beta` else `|x| - beta / 2`."""
    if not beta > 0:
        raise ValueError(f"beta: expected > 0, got {beta}")
    ax = jnp.abs(x)
    return jnp.where(ax < beta, 0.5 * x * x / beta, ax - 0.5 * beta)


def symmetric_roc_transforms(
    roc_scale: jax.Array, rel_pose: jax.Array, ref_pose: jax.Array, sym_transforms: jax.Array
) -> jax.Array:
    """Per-candidate maps from query-camera points to ROC-0.5: `S inv(T_k)`, (B, S, 4, 4).

    Args:
      roc_scale: (B, 4, 4) ROC scale matrices S (reference camera frame).
      rel_pose: (B, 4, 4) rigid T_rel, reference camera -> query camera, metres.
      ref_pose: (B, 4, 4) rigid object -> reference camera pose, metres.
      sym_transforms: (B, S, 4, 4) rigid model-frame symmetries P_k, metres.
    Returns:
      (B, S, 4, 4) `S inv(T_rel T_ref P_k inv(T_ref))`.
    """
    ref = ref_pose[:, None]
    sym_rel = compose(rel_pose[:, None], compose(ref, compose(sym_transforms, invert_affine(ref))))
    return compose(roc_scale[:, None], invert_affine(sym_rel))


def _candidate_losses(
    pred: jax.Array, points: jax.Array, mask: jax.Array, maps: jax.Array, beta: float
) -> jax.Array:
    """(B, S) per-sample sums of smooth-L1 between `pred` and each candidate map's ROC of
    `points`, `CANDIDATE_CHUNK` candidates at a time."""
    b, num = maps.shape[:2]
    chunk = min(CANDIDATE_CHUNK, num)
    blocks = -(-num // chunk)
    pad = blocks * chunk - num
    if pad:
        maps = jnp.concatenate([maps, jnp.broadcast_to(jnp.eye(4), (b, pad, 4, 4))], axis=1)
    grouped = jnp.moveaxis(maps.reshape(b, blocks, chunk, 4, 4), 1, 0)

    def block_losses(block):  # (B, chunk, 4, 4) -> (B, chunk)
        roc = points_to_roc(points[:, None], block)  # (B, chunk, H, W, 3)
        return jnp.sum(mask[:, None] * smooth_l1(pred[:, None] - roc, beta), axis=(2, 3, 4))

    out = jax.lax.map(block_losses, grouped)  # (blocks, B, chunk), one program for any S
    return jnp.moveaxis(out, 0, 1).reshape(b, blocks * chunk)[:, :num]


def _check_shapes(pred: jax.Array, batch: dict) -> None:
    missing = [k for k in LOSS_FIELDS if k not in batch]
    if missing:
        raise ValueError(f"batch: missing loss fields {missing}")
    if pred.ndim != 4 or pred.shape[-1] != 3:
        raise ValueError(f"pred: expected (B, H, W, 3), got {tuple(pred.shape)}")
    b, h, w = pred.shape[:3]
    want = {
        "query_mask": (b, h, w),
        "query_points": (b, h, w, 3),
        "query_roc": (b, h, w, 3),
        "roc_scale": (b, 4, 4),
        "rel_pose": (b, 4, 4),
        "ref_pose": (b, 4, 4),
        "sym_count": (b,),
    }
    for name, shape in want.items():
        if tuple(batch[name].shape) != shape:
            raise ValueError(f"batch['{name}']: expected shape {shape}, got {batch[name].shape}")
    sym = batch["sym_transforms"]
    if sym.ndim != 4 or sym.shape[0] != b or tuple(sym.shape[2:]) != (4, 4):
        raise ValueError(f"batch['sym_transforms']: expected ({b}, S, 4, 4), got {sym.shape}")


def roc_loss_terms(
    pred: jax.Array, batch: dict, *, beta: float = SMOOTH_L1_BETA
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Summed symmetry-aware smooth-L1 over masked pixels and channels, and its element count.

    Args:
      pred: (B, H, W, 3) predicted query ROC (any float dtype; the loss is computed in float32).
      batch: pair-batch dict with at least `LOSS_FIELDS` (shapes as in o2a_jax.data.record).
      beta: smooth-L1 transition point.
    Returns:
      (loss_sum, count, choice): float32 scalar sum, float32 scalar number of summed elements
      (3 x masked pixels), and (B,) int32 chosen candidate (0 = stored GT ROC, k = symmetry k-1).
    """
    _check_shapes(pred, batch)
    pred = pred.astype(jnp.float32)
    mask = batch["query_mask"].astype(jnp.float32)[..., None]  # (B, H, W, 1)
    points = batch["query_points"].astype(jnp.float32)
    stored = batch["query_roc"].astype(jnp.float32)
    maps = symmetric_roc_transforms(
        batch["roc_scale"].astype(jnp.float32),
        batch["rel_pose"].astype(jnp.float32),
        batch["ref_pose"].astype(jnp.float32),
        batch["sym_transforms"].astype(jnp.float32),
    )  # (B, S, 4, 4)
    num_sym = maps.shape[1]

    detached = jax.lax.stop_gradient(pred)
    stored_loss = jnp.sum(mask * smooth_l1(detached - stored, beta), axis=(1, 2, 3))  # (B,)
    cand_loss = _candidate_losses(detached, points, mask, maps, beta)  # (B, S)
    valid = jnp.arange(num_sym)[None, :] < batch["sym_count"][:, None]
    cand_loss = jnp.where(valid, cand_loss, jnp.inf)
    choice = jnp.argmin(jnp.concatenate([stored_loss[:, None], cand_loss], axis=1), axis=1)

    chosen_map = jnp.take_along_axis(maps, jnp.maximum(choice - 1, 0)[:, None, None, None], axis=1)
    chosen_roc = points_to_roc(points, chosen_map[:, 0])  # (B, H, W, 3)
    target = jax.lax.stop_gradient(
        jnp.where((choice == 0)[:, None, None, None], stored, chosen_roc)
    )
    loss_sum = jnp.sum(mask * smooth_l1(pred - target, beta))
    count = 3.0 * jnp.sum(mask)
    return loss_sum, count, choice.astype(jnp.int32)


def roc_loss(pred: jax.Array, batch: dict, *, beta: float = SMOOTH_L1_BETA) -> jax.Array:
    """Single-device batch loss: `loss_sum / max(count, 1)` (0 when no pixel is masked)."""
    loss_sum, count, _ = roc_loss_terms(pred, batch, beta=beta)
    return loss_sum / jnp.maximum(count, 1.0)
