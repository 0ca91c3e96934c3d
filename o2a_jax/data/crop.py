"""Object-centred square crops resized to `out_size` with nearest neighbour (evaluation.md §8.3).

Box: the mask's bounding box x1 = first column with mask, x2 = last + 1 (rows alike),
`w = x2 - x1`, `h = y2 - y1`, centre `c = (x1 + w/2, y1 + h/2)`, side
`s = min(ratio * max(w, h), max_side)`; then `c` and `s` are truncated to integers, and `s` is at
least `MIN_SIDE` = 2 (o2a-jax: a 1-pixel box at r = 1.5 truncates to s = 1, whose window is
empty; s = 2 holds the box's pixel). The window is
`[c_x - s//2, c_x + s//2) x [c_y - s//2, c_y + s//2)` in full-image pixels.

Two variants:
* "train" (official training loader): the window clipped to the image is resized to
  out_size x out_size (no padding, so the aspect ratio is not preserved at image borders);
* "test" (official LM / YCB-V test loaders): an s x s zero canvas receives the clipped window at
  the matching offset (for odd s the last row/column stays 0) and the canvas is resized.

Resizing is OpenCV `INTER_NEAREST`: destination index j samples source index
`min(floor(j * (1 / (out / src))), src - 1)` in float64, the exact expression OpenCV evaluates.
A crop is a precomputed pair of row/column index maps applied as two `take`s (rows, then
columns), so RGB, masks, depth, point and ROC maps of one view are cropped identically; a map may
also be given as the sub-image of the mask's bounding box (`CropWindow.apply(origin=...)`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from o2a_jax.geometry.camera import crop_intrinsics

CropMode = Literal["train", "test"]
CROP_MODES = ("train", "test")
MAX_SIDE = 480
"""Largest crop side in source pixels (official loaders)."""
MIN_SIDE = 2
"""Smallest crop side in source pixels: the window of a one-pixel box holds that pixel."""


@dataclass(frozen=True)
class CropJitter:
    """Random crop perturbation (training augmentation), applied before integer truncation.

    `shift_x`, `shift_y`: centre offset as a fraction of the side s; `scale`: factor on s.
    """

    shift_x: float = 0.0
    shift_y: float = 0.0
    scale: float = 1.0


@dataclass(frozen=True)
class CropWindow:
    """A crop of one view: source window and the destination -> source index maps.

    Attributes:
      x0, y0: window origin in full-image pixels (column, row); negative in "test" mode when the
        window starts outside the image.
      width, height: resize source size in pixels (the clipped window in "train" mode, the s x s
        canvas in "test" mode).
      rows, cols: (out_size,) int64 full-image row / column sampled by each destination row /
        column; -1 where the destination samples zero padding.
      out_size: destination side in pixels.
    """

    x0: int
    y0: int
    width: int
    height: int
    rows: np.ndarray
    cols: np.ndarray
    out_size: int

    def intrinsics(self, K) -> np.ndarray:
        """(3, 3) float64 intrinsics of the resized crop (`geometry.camera.crop_intrinsics`)."""
        return crop_intrinsics(K, self.x0, self.y0, self.width, self.height, self.out_size)

    def apply(self, image: np.ndarray, origin: tuple[int, int] = (0, 0)) -> np.ndarray:
        """Crop `image` to (out_size, out_size, ...); padding is 0 (False).

        `image` (h, w, ...) holds the full-image pixels `[y, y + h) x [x, x + w)` for
        `origin = (x, y)` (default: the whole image). A destination pixel whose source lies
        outside that region reads 0, as padding does, so a sub-image that contains every
        nonzero pixel of the full image gives the crop of the full image.
        """
        image = np.asarray(image)
        if image.ndim < 2:
            raise ValueError(f"image: expected (h, w, ...), got shape {image.shape}")
        x, y = int(origin[0]), int(origin[1])
        rows, row_in = _local_indices(self.rows, y, image.shape[0])
        cols, col_in = _local_indices(self.cols, x, image.shape[1])
        if not (row_in.any() and col_in.any()):
            return np.zeros((self.out_size, self.out_size) + image.shape[2:], image.dtype)
        out = image.take(rows, axis=0).take(cols, axis=1)
        if not row_in.all():
            out[~row_in] = 0
        if not col_in.all():
            out[:, ~col_in] = 0
        return out


def _local_indices(index: np.ndarray, start: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(index map into [start, start + size) clamped to it, inside mask) of one crop axis;
    `index` is -1 at padding."""
    local = index - start
    inside = (index >= 0) & (local >= 0) & (local < size)
    return np.where(inside, local, 0), inside


def mask_bbox(mask) -> tuple[int, int, int, int]:
    """`(x1, y1, x2, y2)` of a non-empty (H, W) bool mask: first column/row, last + 1."""
    mask = np.asarray(mask)
    if mask.ndim != 2 or mask.dtype != bool:
        raise ValueError(f"mask: expected an (H, W) bool mask, got {mask.dtype} {mask.shape}")
    cols = np.flatnonzero(mask.any(axis=0))
    rows = np.flatnonzero(mask.any(axis=1))
    if cols.size == 0:
        raise ValueError("mask: empty, the bounding box is undefined")
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


def square_box(
    bbox: tuple[int, int, int, int],
    ratio: float,
    *,
    max_side: int = MAX_SIDE,
    jitter: CropJitter | None = None,
) -> tuple[int, int, int]:
    """`(c_x, c_y, s)`: integer centre and side of the square crop around `bbox` (see module)."""
    if not ratio > 0:
        raise ValueError(f"ratio: expected > 0, got {ratio}")
    x1, y1, x2, y2 = bbox
    w, h = x2 - x1, y2 - y1
    if w <= 0 or h <= 0:
        raise ValueError(f"bbox: expected x2 > x1 and y2 > y1, got {bbox}")
    side = ratio * max(w, h)
    if jitter is not None:
        side *= jitter.scale
    side = min(side, max_side)
    cx, cy = x1 + w / 2.0, y1 + h / 2.0
    if jitter is not None:
        cx += jitter.shift_x * side
        cy += jitter.shift_y * side
    return int(cx), int(cy), max(int(side), MIN_SIDE)


def nearest_indices(src: int, out: int) -> np.ndarray:
    """(out,) int64 source index of each destination index, OpenCV INTER_NEAREST semantics."""
    if src <= 0 or out <= 0:
        raise ValueError(f"nearest_indices: expected positive sizes, got src={src}, out={out}")
    inv_scale = 1.0 / (out / src)
    idx = np.floor(np.arange(out, dtype=np.float64) * inv_scale).astype(np.int64)
    return np.minimum(idx, src - 1)


def _axis_map(
    centre: int, side: int, size: int, out: int, mode: str
) -> tuple[int, int, np.ndarray]:
    """(origin, source length, (out,) index map) along one axis of an image of `size` pixels."""
    half = side // 2
    start, stop = centre - half, centre + half
    lo, hi = max(start, 0), min(stop, size)
    if hi <= lo:
        raise ValueError(f"crop window [{start}, {stop}) has no pixel inside [0, {size})")
    if mode == "train":
        return lo, hi - lo, lo + nearest_indices(hi - lo, out)
    canvas = nearest_indices(side, out)
    src = start + canvas
    inside = (src >= lo) & (src < hi)
    return start, side, np.where(inside, src, -1)


def crop_window(mask, **options) -> CropWindow:
    """The crop of the view whose processed object mask is `mask` (H, W) bool; `options`
    (ratio, out_size, mode, max_side, jitter) as for `bbox_window`.

    Raises ValueError if the mask is empty or the window has no pixel inside the image (only a
    jittered centre can move it out); callers turn that into a counted sample skip.
    """
    mask = np.asarray(mask)
    return bbox_window(mask_bbox(mask), mask.shape[:2], **options)


def bbox_window(
    bbox: tuple[int, int, int, int],
    image_shape: tuple[int, int],
    *,
    ratio: float,
    out_size: int,
    mode: CropMode = "train",
    max_side: int = MAX_SIDE,
    jitter: CropJitter | None = None,
) -> CropWindow:
    """`crop_window` of a mask given by its bounding box `(x1, y1, x2, y2)` (`mask_bbox`, full
    image pixels) in an image of `image_shape` (H, W); same errors."""
    if mode not in CROP_MODES:
        raise ValueError(f"mode: expected one of {CROP_MODES}, got {mode!r}")
    if out_size <= 0:
        raise ValueError(f"out_size: expected > 0, got {out_size}")
    cx, cy, side = square_box(bbox, ratio, max_side=max_side, jitter=jitter)
    return window_from_box(cx, cy, side, image_shape, out_size=out_size, mode=mode)


def window_from_box(
    cx: int, cy: int, side: int, image_shape: tuple[int, int], *, out_size: int, mode: CropMode
) -> CropWindow:
    """The crop of the square `[c - side//2, c + side//2)` (per axis) of an image of
    `image_shape` (H, W); ValueError if it has no pixel inside the image."""
    if mode not in CROP_MODES:
        raise ValueError(f"mode: expected one of {CROP_MODES}, got {mode!r}")
    height, width = image_shape
    x0, w, cols = _axis_map(int(cx), int(side), width, out_size, mode)
    y0, h, rows = _axis_map(int(cy), int(side), height, out_size, mode)
    return CropWindow(x0=x0, y0=y0, width=w, height=h, rows=rows, cols=cols, out_size=out_size)
