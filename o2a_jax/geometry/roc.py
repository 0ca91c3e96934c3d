"""Reference Object Coordinates (ROC, evaluation.md §8.2): the reference cloud's normalised frame.

From the reference partial cloud P_A (reference camera frame, metres):

    c = (max P_A + min P_A) / 2        (bounding-box centre, per axis)
    e = max_axis (max P_A - min P_A)   (largest bounding-box extent)
    S = [[s I, -s c], [0, 1]],  s = 1 / (1.1 e)
    ROC(x) = S x + 0.5                 (reference values lie in [0.045, 0.955])

The query's ground-truth ROC is `S inv(T_rel) x_q + 0.5` for query-camera points x_q. Every
function takes numpy (host pipeline: float64 math, numpy out in the input float dtype) or jax
arrays (jit-able, jax out).
"""

from __future__ import annotations

import numpy as np

from ._array import array_module, as_float, finish, host_float_dtype, is_traced, prepare
from .pose import invert_rigid, transform_points

ROC_MARGIN = 1.1
"""The reference's largest extent maps to 1 / 1.1 of the unit cube."""

ROC_RULES = ("drop", "clip")


def _check_points_valid(points, valid) -> None:
    if points.ndim not in (2, 3) or points.shape[-1] != 3:
        raise ValueError(f"points: expected (N, 3) or (H, W, 3), got {tuple(points.shape)}")
    if tuple(valid.shape) != tuple(points.shape[:-1]):
        raise ValueError(
            f"valid: shape {tuple(valid.shape)} does not match points shape "
            f"{tuple(points.shape)[:-1]}"
        )
    if valid.dtype != bool:
        raise ValueError(f"valid: expected a boolean mask, got dtype {valid.dtype}")


def roc_scale_matrix(points, valid):
    """ROC scale matrix S (4, 4) of the valid reference points.

    Args:
      points: (N, 3) or (H, W, 3) reference camera-frame points, metres.
      valid: (N,) or (H, W) bool, the reference object pixels.
    Returns:
      (4, 4) S = [[s I, -s c], [0, 1]] (see module doc).
    Raises:
      ValueError on concrete input with no valid point or zero largest extent (e.g. a single
      point). Traced (jit) input cannot raise: there an empty cloud uses c = 0 and a zero or
      empty extent uses e = 1 m, so S stays finite; callers must check the mask themselves.
    """
    xp = array_module(points, valid)
    if xp is np:
        points, valid = np.asarray(points), np.asarray(valid)
    _check_points_valid(points, valid)
    dtype = host_float_dtype(points) if xp is np else None
    points = as_float(xp, points)[0]
    flat = xp.reshape(points, (-1, 3))
    mask = xp.reshape(valid, (-1,))[:, None]
    if not is_traced(valid) and not bool(np.asarray(valid).any()):
        raise ValueError("valid: no valid reference point; the ROC scale is undefined")
    lo = xp.min(xp.where(mask, flat, xp.inf), axis=0)
    hi = xp.max(xp.where(mask, flat, -xp.inf), axis=0)
    extent = xp.max(hi - lo)
    if not is_traced(points, valid) and not float(extent) > 0:
        raise ValueError("points: the valid reference points have zero extent; ROC undefined")
    any_valid = xp.any(mask)
    centre = xp.where(any_valid, (hi + lo) / 2.0, 0.0)
    extent = xp.where(any_valid & (extent > 0), extent, 1.0)
    scale = 1.0 / (ROC_MARGIN * extent)
    top = xp.concatenate([scale * xp.eye(3, dtype=flat.dtype), (-scale * centre)[:, None]], axis=1)
    bottom = xp.asarray([[0.0, 0.0, 0.0, 1.0]], dtype=flat.dtype)
    return finish(xp, xp.concatenate([top, bottom], axis=0), dtype)


def points_to_roc(points, S):
    """ROC of points (..., 3) in the reference camera frame: `S x + 0.5` -> (..., 3).

    S is (4, 4) or batched (*B, 4, 4) with points (*B, ..., 3) (see `transform_points`).
    """
    return transform_points(S, points) + 0.5


def roc_to_points(roc, S):
    """Inverse of `points_to_roc`: `(Y - 0.5) / s + c`, reference camera frame, metres.

    Uses the closed form of S = [[s I, -s c], [0, 1]]: s = S[0, 0], c = -S[:3, 3] / s.
    S is (4, 4) or batched (*B, 4, 4) with roc (*B, ..., 3).
    """
    xp, dtype, (roc, S) = prepare(roc, S)
    if roc.ndim < 1 or roc.shape[-1] != 3:
        raise ValueError(f"roc: expected shape (..., 3), got {tuple(roc.shape)}")
    if S.ndim < 2 or tuple(S.shape[-2:]) != (4, 4):
        raise ValueError(f"S: expected shape (..., 4, 4), got {tuple(S.shape)}")
    extra = (1,) * (roc.ndim - 1 - (S.ndim - 2))
    scale = xp.reshape(S[..., 0, 0], S.shape[:-2] + extra + (1,))
    offset = xp.reshape(S[..., :3, 3], S.shape[:-2] + extra + (3,))
    return finish(xp, (roc - 0.5 - offset) / scale, dtype)


def query_gt_roc(query_points, rel_pose, S):
    """Ground-truth query ROC `S inv(T_rel) x_q + 0.5` (..., 3).

    Args:
      query_points: (..., 3) query camera-frame points, metres.
      rel_pose: (4, 4) rigid T_rel = T_q inv(T_ref), reference camera -> query camera.
      S: (4, 4) reference ROC scale matrix.
    """
    return points_to_roc(transform_points(invert_rigid(rel_pose), query_points), S)


def roc_inside_unit_cube(roc):
    """(...,) bool: all three ROC coordinates of (..., 3) lie in [0, 1] (NaN counts as outside)."""
    xp = array_module(roc)
    roc = xp.asarray(roc)
    return xp.all((roc >= 0.0) & (roc <= 1.0), axis=-1)


def apply_query_roc_rule(roc, mask, rule: str):
    """Handle query ROC values outside the unit cube as the official loaders do (EVAL. 8.2).

    Args:
      roc: (..., H, W, 3) query ground-truth ROC map.
      mask: (..., H, W) bool query object pixels.
      rule: "drop" (training loader): pixels with any coordinate outside [0, 1] leave the mask,
        unless none would survive, in which case the mask is kept unchanged; "clip" (test
        loaders): ROC clipped to [0, 1], mask unchanged.
    Returns:
      (roc, mask): the ROC map zeroed off the returned mask, and that mask. The caller applies
      the mask to the point map as well.
    """
    if rule not in ROC_RULES:
        raise ValueError(f"rule: expected one of {ROC_RULES}, got {rule!r}")
    xp = array_module(roc, mask)
    roc, mask = xp.asarray(roc), xp.asarray(mask)
    if roc.ndim < 3 or roc.shape[-1] != 3:
        raise ValueError(f"roc: expected shape (..., H, W, 3), got {tuple(roc.shape)}")
    if tuple(mask.shape) != tuple(roc.shape[:-1]) or mask.dtype != bool:
        raise ValueError(
            f"mask: expected bool of shape {tuple(roc.shape[:-1])}, got {mask.dtype} "
            f"{tuple(mask.shape)}"
        )
    if rule == "clip":
        roc = xp.clip(roc, 0.0, 1.0)
    else:
        kept = mask & roc_inside_unit_cube(roc)
        survivors = xp.any(kept, axis=(-2, -1), keepdims=True)
        mask = xp.where(survivors, kept, mask)
    roc = xp.where(mask[..., None], roc, xp.zeros_like(roc))
    return roc, mask
