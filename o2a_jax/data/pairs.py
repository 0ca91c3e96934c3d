"""Build one pair record (o2a_jax.data.record) from a reference view and a query view.

The preprocessing of EVALUATION 8.1 - 8.3, shared by every source (synthetic generator, dataset
readers):

1. Back-project both depth maps at full resolution with their own K; object pixels =
   mask & depth > 0 (depth >= 1 mm). Optional depth outlier filter (LM / YCB-V test loaders):
   keep pixels with |z - mean z| <= `depth_outlier_filter` metres.
2. ROC scale S from the reference partial cloud; reference ROC = S x + 0.5.
3. Query GT ROC = S inv(T_rel) x_q + 0.5 with T_rel = T_q inv(T_ref); rule "drop" (training:
   pixels outside the unit cube leave the mask and point map) or "clip" (test loaders).
4. Each view is cropped around its processed mask (`crop.crop_window`) with the same
   nearest-neighbour index map for RGB, mask, points and ROC; crop intrinsics from the window.
5. Symmetries of `ObjectInfo.models_info` (BOP entry, mm) in metres, identity first, padded
   with identities to `max_symmetries`.

Too few object pixels, a degenerate reference cloud or an empty crop raise `SampleSkipped`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from o2a_jax.geometry.camera import backproject_depth
from o2a_jax.geometry.pose import relative_pose
from o2a_jax.geometry.roc import (
    ROC_RULES,
    apply_query_roc_rule,
    points_to_roc,
    query_gt_roc,
    roc_scale_matrix,
)
from o2a_jax.geometry.symmetry import symmetry_transforms

from . import skips
from .crop import CROP_MODES, CropJitter, crop_window
from .record import validate_pair_record
from .skips import SampleSkipped


@dataclass(frozen=True)
class View:
    """One full-resolution RGB-D view of the object.

    rgb: (H, W, 3) uint8; depth: (H, W) float32 metres (0 = missing); mask: (H, W) bool object
    pixels (visible mask); K: (3, 3) intrinsics, px; pose: (4, 4) object -> camera, metres
    (may carry a scale, which cancels in T_rel).
    """

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    K: np.ndarray
    pose: np.ndarray

    def check(self, name: str) -> None:
        """Raise ValueError naming `name` and the field on inconsistent shapes / dtypes."""
        rgb, depth, mask = np.asarray(self.rgb), np.asarray(self.depth), np.asarray(self.mask)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"{name}.rgb: expected (H, W, 3) uint8, got {rgb.dtype} {rgb.shape}")
        if depth.shape != rgb.shape[:2] or not np.issubdtype(depth.dtype, np.floating):
            raise ValueError(
                f"{name}.depth: expected float {rgb.shape[:2]} metres, got {depth.dtype} "
                f"{depth.shape}"
            )
        if mask.shape != rgb.shape[:2] or mask.dtype != bool:
            raise ValueError(
                f"{name}.mask: expected bool {rgb.shape[:2]}, got {mask.dtype} {mask.shape}"
            )
        if np.shape(self.K) != (3, 3):
            raise ValueError(f"{name}.K: expected (3, 3), got {np.shape(self.K)}")
        pose = np.asarray(self.pose)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise ValueError(f"{name}.pose: expected a finite (4, 4) matrix, got {pose.shape}")


@dataclass(frozen=True)
class ObjectInfo:
    """The object of a pair: dataset id, diameter (m, 0 if unknown), BOP models_info entry (mm)."""

    obj_id: int
    diameter_m: float = 0.0
    models_info: Mapping[str, Any] | None = None


def _outlier_filter(depth: np.ndarray, mask: np.ndarray, threshold: float) -> np.ndarray:
    z = depth[mask]
    if z.size == 0:
        return mask
    return mask & (np.abs(depth - z.mean()) <= threshold)


def _object_points(view: View, depth_outlier_filter: float | None):
    """(points (H, W, 3) float32 m, valid (H, W) bool) of the object pixels of `view`."""
    depth = np.asarray(view.depth)
    mask = np.asarray(view.mask)
    points, valid = backproject_depth(depth, np.asarray(view.K), mask)
    if depth_outlier_filter is not None:
        valid = _outlier_filter(depth, valid, depth_outlier_filter)
        points = np.where(valid[..., None], points, np.float32(0))
    return points, valid


def _symmetries(obj: ObjectInfo, max_symmetries: int, step: float) -> tuple[np.ndarray, int]:
    if obj.models_info is None:
        eye = np.broadcast_to(np.eye(4, dtype=np.float32), (max_symmetries, 4, 4)).copy()
        return eye, 1
    return symmetry_transforms(
        obj.models_info,
        max_sym_disc_step=step,
        max_count=max_symmetries,
        unit_scale=1e-3,
        name=f"obj {obj.obj_id}",
    )


def make_pair_record(
    ref_view: View,
    query_view: View,
    obj: ObjectInfo,
    *,
    crop_size: int = 192,
    crop_ratio: float = 1.2,
    crop_mode: str = "train",
    roc_rule: str = "drop",
    max_symmetries: int = 64,
    max_sym_disc_step: float = 0.05,
    depth_outlier_filter: float | None = None,
    min_ref_pixels: int = 1,
    min_query_pixels: int = 50,
    ref_jitter: CropJitter | None = None,
    query_jitter: CropJitter | None = None,
) -> dict[str, np.ndarray]:
    """The pair record of (reference, query) views of `obj` (fields: `record.PAIR_FIELDS`).

    Args:
      ref_view, query_view: full-resolution views (see `View`).
      obj: the object (id, diameter, symmetry entry).
      crop_size: output crop side, px. crop_ratio: box enlargement r (1.2 train, 1.5 official
        test loaders). crop_mode: "train" (clipped window resized) or "test" (zero-padded
        square canvas).
      roc_rule: "drop" (training) or "clip" (test) for query ROC outside [0, 1].
      max_symmetries, max_sym_disc_step: symmetry padding and discretisation (EVALUATION 5).
      depth_outlier_filter: metres, or None for no filter (official LM / YCB-V: 0.1).
      min_ref_pixels, min_query_pixels: minimum object pixels (full resolution, after filtering
        and the ROC rule) below which the pair is skipped.
      ref_jitter, query_jitter: optional crop perturbations (training augmentation).
    Returns:
      The pair record, validated.
    Raises:
      SampleSkipped: too few pixels, degenerate reference cloud, empty crop window.
      ValueError: inconsistent inputs or settings (names the argument).
    """
    if crop_mode not in CROP_MODES:
        raise ValueError(f"crop_mode: expected one of {CROP_MODES}, got {crop_mode!r}")
    if roc_rule not in ROC_RULES:
        raise ValueError(f"roc_rule: expected one of {ROC_RULES}, got {roc_rule!r}")
    ref_view.check("ref_view")
    query_view.check("query_view")

    ref_points, ref_valid = _object_points(ref_view, depth_outlier_filter)
    n_ref = int(ref_valid.sum())
    if n_ref < max(min_ref_pixels, 1):
        raise SampleSkipped(skips.REF_TOO_FEW_PIXELS, f"{n_ref} < {min_ref_pixels}")
    try:
        scale = roc_scale_matrix(ref_points, ref_valid)
    except ValueError as err:
        raise SampleSkipped(skips.REF_DEGENERATE, str(err)) from err
    ref_roc = np.where(ref_valid[..., None], points_to_roc(ref_points, scale), np.float32(0))

    rel = relative_pose(
        np.asarray(ref_view.pose, np.float64), np.asarray(query_view.pose, np.float64)
    )
    q_points, q_valid = _object_points(query_view, depth_outlier_filter)
    q_roc = query_gt_roc(q_points.astype(np.float64), rel, scale.astype(np.float64))
    q_roc, q_mask = apply_query_roc_rule(q_roc, q_valid, roc_rule)
    q_points = np.where(q_mask[..., None], q_points, np.float32(0))
    n_query = int(q_mask.sum())
    if n_query < max(min_query_pixels, 1):
        raise SampleSkipped(skips.QUERY_TOO_FEW_PIXELS, f"{n_query} < {min_query_pixels}")

    try:
        ref_win = crop_window(
            ref_valid, ratio=crop_ratio, out_size=crop_size, mode=crop_mode, jitter=ref_jitter
        )
        q_win = crop_window(
            q_mask, ratio=crop_ratio, out_size=crop_size, mode=crop_mode, jitter=query_jitter
        )
    except ValueError as err:
        raise SampleSkipped(skips.CROP_EMPTY, str(err)) from err

    syms, sym_count = _symmetries(obj, max_symmetries, max_sym_disc_step)
    f32 = np.float32
    record = {
        "ref_rgb": ref_win.apply(ref_view.rgb).astype(f32) / f32(255),
        "ref_mask": ref_win.apply(ref_valid),
        "ref_points": ref_win.apply(ref_points).astype(f32),
        "ref_roc": ref_win.apply(ref_roc).astype(f32),
        "ref_K": ref_win.intrinsics(ref_view.K).astype(f32),
        "ref_K_full": np.asarray(ref_view.K, f32),
        "ref_pose": np.asarray(ref_view.pose, f32),
        "query_rgb": q_win.apply(query_view.rgb).astype(f32) / f32(255),
        "query_mask": q_win.apply(q_mask),
        "query_points": q_win.apply(q_points).astype(f32),
        "query_roc": q_win.apply(q_roc).astype(f32),
        "query_K": q_win.intrinsics(query_view.K).astype(f32),
        "query_K_full": np.asarray(query_view.K, f32),
        "query_pose": np.asarray(query_view.pose, f32),
        "roc_scale": np.asarray(scale, f32),
        "rel_pose": np.asarray(rel, f32),
        "sym_transforms": syms.astype(f32),
        "sym_count": np.asarray(sym_count, np.int32),
        "obj_id": np.asarray(obj.obj_id, np.int32),
        "diameter": np.asarray(obj.diameter_m, f32),
    }
    validate_pair_record(record, crop_size=crop_size, max_symmetries=max_symmetries)
    return record
