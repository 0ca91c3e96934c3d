"""PLY point clouds of a predicted ROC map, coloured by the query image.

The points are the query crop's object pixels (row-major order), in two frames:
- `pred_roc.ply`: the predicted ROC values themselves, the unit cube [0, 1]^3 (unitless);
- `pred_points_ref_camera.ply`: mapped back by S^-1 (`geometry.roc.roc_to_points`) into the
  reference camera frame, metres: the query object as the model places it in the reference view.

Files are PLY 1.0 (`data.readers.ply.write_ply`), binary little-endian by default (ASCII on
request): one `vertex` element with float x, y, z and uchar red, green, blue. An empty mask gives
a valid empty cloud (0 vertices), not an error; non-finite predictions are refused.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from o2a_jax.data.readers.ply import write_ply
from o2a_jax.geometry.roc import roc_to_points

from .drawing import to_uint8_rgb


def roc_point_cloud(roc: np.ndarray, mask: np.ndarray, rgb: np.ndarray):
    """(ROC values (N, 3) float64, colours (N, 3) uint8) of the `mask` pixels.

    roc (H, W, 3) predicted ROC; mask (H, W) bool; rgb (H, W, 3) uint8 or float in [0, 1].
    """
    roc, mask, rgb = np.asarray(roc), np.asarray(mask, bool), np.asarray(rgb)
    if roc.ndim != 3 or roc.shape[-1] != 3:
        raise ValueError(f"roc: expected shape (H, W, 3), got {roc.shape}")
    if mask.shape != roc.shape[:2] or rgb.shape != roc.shape:
        raise ValueError(
            f"mask {mask.shape} and rgb {rgb.shape} must match the roc map {roc.shape[:2]}"
        )
    values = roc[mask].astype(np.float64)
    bad = int(np.count_nonzero(~np.isfinite(values).all(axis=1)))
    if bad:
        raise ValueError(f"roc: {bad} of {len(values)} object pixels are not finite")
    return values, to_uint8_rgb(rgb)[mask]


def export_roc_clouds(directory: str | Path, roc, mask, rgb, roc_scale, binary: bool = True):
    """Write `pred_roc.ply` (ROC cube) and `pred_points_ref_camera.ply` (metres, reference
    camera frame, S^-1 of the same points; roc_scale (4, 4) S) into `directory`; returns
    {file name: vertex count}."""
    points, colours = roc_point_cloud(roc, mask, rgb)
    metres = roc_to_points(points, np.asarray(roc_scale, np.float64))
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    written = {}
    for name, cloud in (("pred_roc.ply", points), ("pred_points_ref_camera.ply", metres)):
        write_ply(directory / name, cloud, colors=colours, binary=binary)
        written[name] = len(cloud)
    return written
