"""Build one pair record (o2a_jax.data.record) from a reference view and a query view.

The preprocessing of evaluation.md §8.1-8.3, shared by every source (synthetic generator, dataset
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
   with identities to `max_symmetries`; a larger set is a counted skip or the identity alone,
   by `symmetry_overflow` (`record_symmetries`).

Too few object pixels, a degenerate reference cloud, an empty crop window or (by
`symmetry_overflow`) a symmetry set larger than the padding raise `SampleSkipped`.

Only object pixels matter, so the work is confined to each view's mask box: depth and K are
validated on the whole frame, but back-projection (K shifted to the box origin), ROC and the ROC
rule run on the box of the input mask, S on the reference cloud only, and crops gather from the
box arrays (`CropWindow.apply(origin=...)`). The record equals the full-frame computation
(tests/data/test_crop_pairs.py compares them); symmetries are cached on the `ObjectInfo`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from o2a_jax.geometry.camera import backproject_depth, validate_depth, validate_intrinsics
from o2a_jax.geometry.pose import relative_pose
from o2a_jax.geometry.roc import (
    apply_query_roc_rule,
    points_to_roc,
    query_gt_roc,
    roc_scale_matrix,
)
from o2a_jax.geometry.symmetry import symmetry_transforms

from . import skips
from .crop import CropJitter, CropWindow, bbox_window, mask_bbox
from .record import unit_rgb, validate_pair_record
from .record_settings import RECORD_SETTING_NAMES, RecordSettings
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
    """The object of a pair: dataset id, diameter (m, 0 if unknown), BOP models_info entry (mm).

    `symmetries` computes the discretised symmetry set once per (max_count, step) and keeps it
    on the instance: build one ObjectInfo per object and reuse it (do not mutate `models_info`
    afterwards).
    """

    obj_id: int
    diameter_m: float = 0.0
    models_info: Mapping[str, Any] | None = None
    _symmetry_cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def symmetry_set(self, step: float) -> tuple[np.ndarray, int]:
        """(transforms (count, 4, 4) float32 read-only, metres, model frame; count): the whole
        discretised set of `models_info` at `step`, identity first (the identity alone
        without one), any size (`geometry.symmetry.symmetry_transforms`); cached per step."""
        key = ("set", float(step))
        if key not in self._symmetry_cache:
            if self.models_info is None:
                transforms, count = np.eye(4, dtype=np.float32)[None], 1
            else:
                transforms, count = symmetry_transforms(
                    self.models_info,
                    max_sym_disc_step=step,
                    unit_scale=1e-3,
                    name=f"obj {self.obj_id}",
                )
            transforms.flags.writeable = False
            self._symmetry_cache[key] = (transforms, count)
        return self._symmetry_cache[key]

    def symmetries(self, max_count: int, step: float) -> tuple[np.ndarray, int]:
        """(transforms (max_count, 4, 4) float32 read-only, metres, model frame; count): the
        `symmetry_set` padded with identities; ValueError if it has more than `max_count`."""
        key = (int(max_count), float(step))
        if key not in self._symmetry_cache:
            full, count = self.symmetry_set(step)
            if count > max_count:
                raise ValueError(
                    f"obj {self.obj_id}: needs {count} symmetry transforms at step {step}, "
                    f"more than max_count={max_count}"
                )
            pad = np.broadcast_to(np.eye(4, dtype=np.float32), (max_count - count, 4, 4))
            transforms = np.concatenate([full, pad], axis=0)
            transforms.flags.writeable = False
            self._symmetry_cache[key] = (transforms, count)
        return self._symmetry_cache[key]


def record_symmetries(obj: ObjectInfo, settings: RecordSettings) -> tuple[np.ndarray, int]:
    """The record's (max_symmetries, 4, 4) symmetry set and count (evaluation.md §5).

    A set larger than `max_symmetries` follows `settings.symmetry_overflow`: "skip" raises
    SampleSkipped (SYMMETRIES_OVER_PADDING, counted; training, whose loss needs every
    transform) and "identity" gives the identity alone, count 1 (evaluation, whose metrics
    take the object's whole set from its models_info).
    """
    step, max_count = settings.max_sym_disc_step, settings.max_symmetries
    count = obj.symmetry_set(step)[1]
    if count <= max_count:
        return obj.symmetries(max_count, step)
    if settings.symmetry_overflow == "skip":
        raise SampleSkipped(
            skips.SYMMETRIES_OVER_PADDING,
            f"obj {obj.obj_id}: {count} symmetry transforms at step {step} > "
            f"max_symmetries {max_count}",
        )
    return np.broadcast_to(np.eye(4, dtype=np.float32), (max_count, 4, 4)), 1


@dataclass(frozen=True)
class _ObjectPixels:
    """The object pixels of one view, inside the bounding box of its input mask.

    x, y: box origin (column, row) in full-image pixels; points: (h, w, 3) float32 camera-frame
    metres of the box pixels, 0 off `valid`; valid: (h, w) bool object pixels. Pixels outside
    the box are not object pixels, so crops of these box arrays at `origin` equal crops of the
    full-frame maps (`CropWindow.apply`).
    """

    x: int
    y: int
    points: np.ndarray
    valid: np.ndarray

    @property
    def origin(self) -> tuple[int, int]:
        return self.x, self.y

    def bbox(self, valid: np.ndarray) -> tuple[int, int, int, int]:
        """Full-image `(x1, y1, x2, y2)` of a non-empty (h, w) box mask (`crop.mask_bbox`)."""
        x1, y1, x2, y2 = mask_bbox(valid)
        return x1 + self.x, y1 + self.y, x2 + self.x, y2 + self.y


def _outlier_filter(depth: np.ndarray, mask: np.ndarray, threshold: float) -> np.ndarray:
    z = depth[mask]
    if z.size == 0:
        return mask
    return mask & (np.abs(depth - z.mean()) <= threshold)


def _object_pixels(view: View, name: str, depth_outlier_filter: float | None) -> _ObjectPixels:
    """Back-project the object pixels of `view` (docs/evaluation.md §8.1) inside its mask's box.

    The whole depth map and K are validated (ValueError names `name`); only the box of
    `view.mask` is back-projected, with K shifted to the box origin.
    """
    depth = validate_depth(np.asarray(view.depth), f"{name}.depth")
    K = validate_intrinsics(view.K, f"{name}.K")
    mask = np.asarray(view.mask)
    if not mask.any():
        empty = np.zeros((0, 0), bool)
        return _ObjectPixels(0, 0, np.zeros((0, 0, 3), np.float32), empty)
    x1, y1, x2, y2 = mask_bbox(mask)
    K_box = K.copy()
    K_box[0, 2] -= x1
    K_box[1, 2] -= y1
    depth_box = depth[y1:y2, x1:x2]
    points, valid = backproject_depth(depth_box, K_box, mask[y1:y2, x1:x2])
    if depth_outlier_filter is not None:
        valid = _outlier_filter(depth_box, valid, depth_outlier_filter)
        points = np.where(valid[..., None], points, np.float32(0))
    return _ObjectPixels(x1, y1, points, valid)


def _resolve_settings(settings: RecordSettings | None, overrides: Mapping[str, Any]):
    """`settings` (default RecordSettings()) with `overrides` replacing some of its fields."""
    s = settings if settings is not None else RecordSettings()
    if not overrides:
        return s
    unknown = sorted(set(overrides) - set(RECORD_SETTING_NAMES))
    if unknown:
        raise ValueError(f"make_pair_record: unknown settings {unknown}")
    return dataclasses.replace(s.record_settings(), **overrides)


@dataclass(frozen=True)
class _ReferenceSide:
    """The reference's object pixels, ROC scale S (4, 4) and ROC map (h, w, 3) of its box."""

    pixels: _ObjectPixels
    scale: np.ndarray
    roc: np.ndarray


def _reference_side(ref_view: View, s: RecordSettings) -> _ReferenceSide:
    """Steps 1-2: reference object pixels, S and the reference ROC; SampleSkipped for too few
    pixels or a degenerate cloud."""
    ref = _object_pixels(ref_view, "ref_view", s.depth_outlier_filter)
    n_ref = int(ref.valid.sum())
    if n_ref < max(s.min_ref_pixels, 1):
        raise SampleSkipped(skips.REF_TOO_FEW_PIXELS, f"{n_ref} < {s.min_ref_pixels}")
    cloud = ref.points[ref.valid]
    try:
        scale = roc_scale_matrix(cloud, np.ones(len(cloud), bool))
    except ValueError as err:
        raise SampleSkipped(skips.REF_DEGENERATE, str(err)) from err
    roc = np.where(ref.valid[..., None], points_to_roc(ref.points, scale), np.float32(0))
    return _ReferenceSide(ref, scale, roc)


@dataclass(frozen=True)
class _QuerySide:
    """The query's object pixels, GT ROC (h, w, 3), mask and points after the ROC rule."""

    pixels: _ObjectPixels
    roc: np.ndarray
    mask: np.ndarray
    points: np.ndarray


def _query_side(query_view: View, rel: np.ndarray, scale: np.ndarray, s) -> _QuerySide:
    """Step 3: query object pixels and GT ROC under `s.roc_rule`; SampleSkipped for too few
    pixels."""
    query = _object_pixels(query_view, "query_view", s.depth_outlier_filter)
    if not query.valid.any():
        raise SampleSkipped(skips.QUERY_TOO_FEW_PIXELS, f"0 < {s.min_query_pixels}")
    q_roc = query_gt_roc(query.points.astype(np.float64), rel, scale.astype(np.float64))
    q_roc, q_mask = apply_query_roc_rule(q_roc, query.valid, s.roc_rule)
    n_query = int(q_mask.sum())
    if n_query < max(s.min_query_pixels, 1):
        raise SampleSkipped(skips.QUERY_TOO_FEW_PIXELS, f"{n_query} < {s.min_query_pixels}")
    q_points = np.where(q_mask[..., None], query.points, np.float32(0))
    return _QuerySide(query, q_roc.astype(np.float32), q_mask, q_points)


def _crop_windows(ref_view, query_view, ref, query, s, ref_jitter, query_jitter):
    """Step 4: the crop windows of both views around their processed masks; SampleSkipped for
    an empty window."""
    window_kw = {"ratio": s.crop_ratio, "out_size": s.crop_size, "mode": s.crop_mode}
    try:
        ref_win = bbox_window(
            ref.pixels.bbox(ref.pixels.valid), np.shape(ref_view.mask), jitter=ref_jitter,
            **window_kw,
        )  # fmt: skip
        q_win = bbox_window(
            query.pixels.bbox(query.mask), np.shape(query_view.mask), jitter=query_jitter,
            **window_kw,
        )  # fmt: skip
    except ValueError as err:
        raise SampleSkipped(skips.CROP_EMPTY, str(err)) from err
    return ref_win, q_win


def _side_fields(
    side: str,
    window: CropWindow,
    view: View,
    mask: np.ndarray,
    points: np.ndarray,
    roc: np.ndarray,
    origin: tuple[int, int],
) -> dict[str, np.ndarray]:
    """The `<side>_*` crop fields of a pair record (`record.PAIR_FIELDS`): the view's RGB, the
    side's mask, points and ROC maps (full-image arrays whose pixel (0, 0) is at `origin`) cut
    by `window`, the crop and full intrinsics and the view's pose, float32."""
    f32 = np.float32
    return {
        f"{side}_rgb": unit_rgb(window.apply(view.rgb)),
        f"{side}_mask": window.apply(mask, origin),
        f"{side}_points": window.apply(points, origin),
        f"{side}_roc": window.apply(roc, origin),
        f"{side}_K": window.intrinsics(view.K).astype(f32),
        f"{side}_K_full": np.asarray(view.K, f32),
        f"{side}_pose": np.asarray(view.pose, f32),
    }


def make_pair_record(
    ref_view: View,
    query_view: View,
    obj: ObjectInfo,
    settings: RecordSettings | None = None,
    *,
    ref_jitter: CropJitter | None = None,
    query_jitter: CropJitter | None = None,
    **setting_overrides: Any,
) -> dict[str, np.ndarray]:
    """The pair record of (reference, query) views of `obj` (fields: `record.PAIR_FIELDS`).

    Args:
      ref_view, query_view: full-resolution views (see `View`).
      obj: the object (id, diameter, symmetry entry).
      settings: crop, ROC rule, symmetry and pixel-count settings (`RecordSettings`, default
        its defaults); `setting_overrides` replace some of its fields (e.g. `crop_size=32`).
      ref_jitter, query_jitter: optional crop perturbations (training augmentation).
    Returns:
      The pair record, validated.
    Raises:
      SampleSkipped: too few pixels, degenerate reference cloud, empty crop window, a
        symmetry set larger than `max_symmetries` under `symmetry_overflow="skip"`.
      ValueError: inconsistent inputs or settings (names the argument or the setting).
    """
    s = _resolve_settings(settings, setting_overrides)
    ref_view.check("ref_view")
    query_view.check("query_view")
    syms, sym_count = record_symmetries(obj, s)
    ref = _reference_side(ref_view, s)
    rel = relative_pose(
        np.asarray(ref_view.pose, np.float64), np.asarray(query_view.pose, np.float64)
    )
    query = _query_side(query_view, rel, ref.scale, s)
    ref_win, q_win = _crop_windows(ref_view, query_view, ref, query, s, ref_jitter, query_jitter)
    f32 = np.float32
    r, q = ref.pixels, query.pixels
    record = {
        **_side_fields("ref", ref_win, ref_view, r.valid, r.points, ref.roc, r.origin),
        **_side_fields("query", q_win, query_view, query.mask, query.points, query.roc, q.origin),
        "roc_scale": np.asarray(ref.scale, f32),
        "rel_pose": np.asarray(rel, f32),
        "sym_transforms": syms.astype(f32),
        "sym_count": np.asarray(sym_count, np.int32),
        "obj_id": np.asarray(obj.obj_id, np.int32),
        "diameter": np.asarray(obj.diameter_m, f32),
    }
    validate_pair_record(record, crop_size=s.crop_size, max_symmetries=s.max_symmetries)
    return record
