"""Pictures with OpenCV + numpy: pose overlays (axes + 3-D box), ROC maps, line charts, histograms.

All images are (H, W, 3) uint8 **RGB** (converted to BGR only when written by `write_png`).
Poses are (4, 4) object-to-camera, metres; K (3, 3) pixels; boxes are the model's axis-aligned
bounding box in the model frame (metres).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ..geometry.camera import project_points
from ..geometry.pose import transform_points

PRED_COLOR = (40, 220, 40)  # green, as the paper's qualitative figure
GT_COLOR = (235, 60, 200)  # pink
AXIS_COLORS = ((230, 40, 40), (40, 200, 40), (40, 90, 240))  # x red, y green, z blue
SERIES_COLORS = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127),
)  # fmt: skip
_FONT = cv2.FONT_HERSHEY_SIMPLEX

# Edges of a box whose 8 corners are indexed by bits (x, y, z) = (i & 1, i >> 1 & 1, i >> 2 & 1).
_BOX_EDGES = tuple((i, i | bit) for i in range(8) for bit in (1, 2, 4) if not i & bit)


def to_uint8_rgb(image) -> np.ndarray:
    """(H, W, 3) uint8 from uint8 or float in [0, 1]; grey (H, W) is stacked to 3 channels."""
    image = np.asarray(image)
    if image.ndim == 2:
        image = np.stack([image] * 3, axis=-1)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image: expected (H, W, 3) or (H, W), got shape {image.shape}")
    if image.dtype == np.uint8:
        return image.copy()
    return (np.clip(np.asarray(image, np.float64), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def box_corners(lo, hi) -> np.ndarray:
    """(8, 3) corners of the axis-aligned box [lo, hi] (bit order of `_BOX_EDGES`)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    return np.array([[(hi if i >> k & 1 else lo)[k] for k in range(3)] for i in range(8)])


def _pixels(points_cam: np.ndarray, K) -> np.ndarray | None:
    """Rounded int pixel coordinates (N, 2), or None when a point is not in front of the camera."""
    if np.any(points_cam[:, 2] <= 1e-6):
        return None
    uv = project_points(points_cam, np.asarray(K, np.float64))
    if not np.all(np.isfinite(uv)) or np.abs(uv).max() > 1e5:
        return None
    return np.round(uv).astype(np.int32)


def draw_pose(image, K, pose, corners, *, color, axis_length: float, thickness: int = 1):
    """Draw `pose`'s 3-D box (in `color`) and axes (x red, y green, z blue) on RGB `image`.

    Args:
      image: (H, W, 3) uint8, modified in place and returned.
      K: (3, 3) intrinsics of `image`, pixels.
      pose: (4, 4) object-to-camera pose, metres.
      corners: (8, 3) model-frame box corners (`box_corners`), metres.
      axis_length: axis length, metres.
    Parts behind the camera are not drawn.
    """
    pose = np.asarray(pose, np.float64)
    box = _pixels(transform_points(pose, np.asarray(corners, np.float64)), K)
    if box is not None:
        for a, b in _BOX_EDGES:
            cv2.line(
                image,
                tuple(map(int, box[a])),
                tuple(map(int, box[b])),
                color,
                thickness,
                cv2.LINE_AA,
            )
    axes = np.vstack([np.zeros(3), np.eye(3) * axis_length])
    ends = _pixels(transform_points(pose, axes), K)
    if ends is not None:
        for k in range(3):
            cv2.line(
                image,
                tuple(map(int, ends[0])),
                tuple(map(int, ends[k + 1])),
                AXIS_COLORS[k],
                thickness + 1,
                cv2.LINE_AA,
            )
    return image


def pose_overlay(image, K, corners, pose_pred, pose_gt=None, *, label: str = "") -> np.ndarray:
    """A copy of `image` with the predicted (green box) and GT (pink box) poses drawn.

    `corners` (8, 3) model-frame box (metres); the axis length is half the box diagonal.
    """
    out = to_uint8_rgb(image)
    corners = np.asarray(corners, np.float64)
    length = 0.5 * float(np.linalg.norm(corners.max(0) - corners.min(0)))
    thickness = max(1, round(out.shape[0] / 240))
    if pose_gt is not None:
        draw_pose(out, K, pose_gt, corners, color=GT_COLOR, axis_length=length, thickness=thickness)
    if pose_pred is not None:
        draw_pose(
            out, K, pose_pred, corners, color=PRED_COLOR, axis_length=length, thickness=thickness
        )
    if label:
        cv2.putText(out, label, (4, 14), _FONT, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def upscale(image, factor: int, K=None):
    """Nearest-neighbour upscale by an integer `factor`; with K also the matching intrinsics.

    Pixel centres: source pixel u covers destination pixels f u .. f u + f - 1, whose centre
    is f u + (f - 1) / 2, so K' = [[f fx, f s, f cx + (f - 1) / 2], [0, f fy, f cy + (f - 1) / 2],
    [0, 0, 1]].
    """
    factor = int(factor)
    image = to_uint8_rgb(image)
    big = np.repeat(np.repeat(image, factor, axis=0), factor, axis=1)
    if K is None:
        return big
    K = np.asarray(K, np.float64).copy()
    K[:2] *= factor
    K[:2, 2] += (factor - 1) / 2.0
    return big, K


def roc_image(roc, mask=None) -> np.ndarray:
    """A ROC map (H, W, 3) in [0, 1] as RGB uint8 (x -> red, y -> green, z -> blue), 0 off-mask."""
    roc = np.clip(np.asarray(roc, np.float64), 0.0, 1.0)
    if mask is not None:
        roc = np.where(np.asarray(mask, bool)[..., None], roc, 0.0)
    return to_uint8_rgb(roc)


def labelled(image, text: str) -> np.ndarray:
    """`image` (RGB uint8) with a caption strip above it."""
    image = to_uint8_rgb(image)
    strip = np.full((18, image.shape[1], 3), 255, np.uint8)
    cv2.putText(strip, text, (3, 13), _FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([strip, image])


def hstack(images: Sequence[np.ndarray], gap: int = 4) -> np.ndarray:
    """Images side by side (each resized to the first one's height), white gaps."""
    height = images[0].shape[0]
    parts = []
    for i, image in enumerate(images):
        image = to_uint8_rgb(image)
        if image.shape[0] != height:
            width = max(1, round(image.shape[1] * height / image.shape[0]))
            image = cv2.resize(image, (width, height), interpolation=cv2.INTER_NEAREST)
        if i:
            parts.append(np.full((height, gap, 3), 255, np.uint8))
        parts.append(image)
    return np.hstack(parts)


def write_png(path: str | Path, image) -> Path:
    """Write an RGB image as PNG (parent folders created); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(to_uint8_rgb(image), cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
    return path


def _nice_ticks(lo: float, hi: float, count: int = 5) -> np.ndarray:
    span = max(hi - lo, 1e-12)
    raw = span / count
    mag = 10 ** np.floor(np.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=raw)
    return np.arange(np.ceil(lo / step) * step, hi + 0.5 * step, step)


class _Chart:
    """A white canvas with a plot area mapping data (x, y) to pixels."""

    def __init__(self, xlim, ylim, title: str, xlabel: str, ylabel: str, size=(640, 420)) -> None:
        self.width, self.height = size
        self.left, self.right, self.top, self.bottom = 64, 16, 30, 46
        self.xlim = (float(xlim[0]), float(xlim[1]) if xlim[1] > xlim[0] else xlim[0] + 1.0)
        self.ylim = (float(ylim[0]), float(ylim[1]) if ylim[1] > ylim[0] else ylim[0] + 1.0)
        self.image = np.full((self.height, self.width, 3), 255, np.uint8)
        self._frame(title, xlabel, ylabel)

    def px(self, x, y) -> np.ndarray:
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        w = self.width - self.left - self.right
        h = self.height - self.top - self.bottom
        u = self.left + (x - self.xlim[0]) / (self.xlim[1] - self.xlim[0]) * w
        v = self.top + h - (y - self.ylim[0]) / (self.ylim[1] - self.ylim[0]) * h
        return np.stack([u, v], axis=-1).round().astype(np.int32)

    def _frame(self, title, xlabel, ylabel) -> None:
        img = self.image
        x0, y0 = self.left, self.height - self.bottom
        x1, y1 = self.width - self.right, self.top
        for tick in _nice_ticks(*self.xlim):
            u = int(self.px(tick, self.ylim[0])[0])
            cv2.line(img, (u, y0), (u, y1), (230, 230, 230), 1)
            cv2.putText(img, f"{tick:g}", (u - 10, y0 + 16), _FONT, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
        for tick in _nice_ticks(*self.ylim):
            v = int(self.px(self.xlim[0], tick)[1])
            cv2.line(img, (x0, v), (x1, v), (230, 230, 230), 1)
            cv2.putText(img, f"{tick:g}", (4, v + 4), _FONT, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.rectangle(img, (x0, y1), (x1, y0), (0, 0, 0), 1)
        cv2.putText(img, title, (x0, 20), _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(
            img,
            xlabel,
            (x0 + (x1 - x0) // 2 - 4 * len(xlabel), self.height - 8),
            _FONT,
            0.42,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
        cv2.putText(img, ylabel, (4, y1 - 8), _FONT, 0.42, (0, 0, 0), 1, cv2.LINE_AA)

    def legend(self, names: Sequence[str]) -> None:
        for i, name in enumerate(names):
            color = SERIES_COLORS[i % len(SERIES_COLORS)]
            v = self.top + 14 + 16 * i
            u = self.width - self.right - 170
            cv2.line(self.image, (u, v - 4), (u + 20, v - 4), color, 2)
            cv2.putText(self.image, name[:22], (u + 26, v), _FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)


def line_chart(
    series: dict[str, tuple[np.ndarray, np.ndarray]],
    *,
    title: str,
    xlabel: str,
    ylabel: str,
    ylim=(0.0, 1.0),
) -> np.ndarray:
    """A line chart (RGB uint8) of named (x, y) series, e.g. recall-vs-threshold curves."""
    if not series:
        raise ValueError("series: expected at least one (x, y) curve")
    xs = np.concatenate([np.asarray(x, np.float64) for x, _ in series.values()])
    chart = _Chart((float(xs.min()), float(xs.max())), ylim, title, xlabel, ylabel)
    for i, (x, y) in enumerate(series.values()):
        pts = chart.px(x, np.clip(np.asarray(y, np.float64), *ylim))
        cv2.polylines(
            chart.image,
            [pts.reshape(-1, 1, 2)],
            False,
            SERIES_COLORS[i % len(SERIES_COLORS)],
            2,
            cv2.LINE_AA,
        )
    chart.legend(list(series))
    return chart.image


def histogram_chart(
    values, *, bins: int = 30, value_range=None, title: str, xlabel: str
) -> np.ndarray:
    """A histogram (RGB uint8) of finite `values`; non-finite values are counted in the title."""
    values = np.asarray(values, np.float64).reshape(-1)
    finite = values[np.isfinite(values)]
    if value_range is None:
        hi = float(np.percentile(finite, 99)) if finite.size else 1.0
        value_range = (0.0, hi if hi > 0 else 1.0)
    counts, edges = np.histogram(np.clip(finite, *value_range), bins=bins, range=value_range)
    extra = values.size - finite.size
    title = f"{title} (n={values.size}" + (f", {extra} non-finite)" if extra else ")")
    chart = _Chart(
        value_range, (0.0, max(1.0, float(counts.max(initial=0)) * 1.1)), title, xlabel, "count"
    )
    for count, a, b in zip(counts, edges[:-1], edges[1:], strict=True):
        if count:
            p0, p1 = chart.px(a, 0.0), chart.px(b, float(count))
            cv2.rectangle(
                chart.image,
                (int(p0[0]) + 1, int(p1[1])),
                (int(p1[0]) - 1, int(p0[1])),
                SERIES_COLORS[0],
                -1,
            )
    return chart.image
