"""Visible Surface Discrepancy (VSD, BOP'19 visibility, evaluation.md §6) with the project renderer.

    dist(u, v) = z(u, v) * sqrt(1 + ((u - c_x) / f_x)^2 + ((v - c_y) / f_y)^2)
    V   = [dist_gt > 0] & ([dist_gt - dist_t <= delta] | [dist_t = 0])
    V^  = ([dist_est > 0] & ([dist_est - dist_t <= delta] | [dist_t = 0])) | (V & [dist_est > 0])
    e(tau) = (#{p in V & V^ : |dist_gt - dist_est| / d >= tau} + |V | V^| - |V & V^|) / |V | V^|

(1 when the union is empty). Distances are in millimetres, the visibility differences in float32
as in the BOP toolkit; `delta` = 15 mm, tau in `metrics.bop.VSD_TAUS`. The model depth maps
`dist_est`, `dist_gt` are rendered with both triangle sides (`vsd_renderer`, evaluation.md §6.2):
`vsd_error` refuses a renderer that declares back-face culling, which would render the far side
of a mesh wound inward. Correctness and recalls: `o2a_jax.metrics.bop.vsd_correct` / `recalls`
/ `average_recall(vsd=...)`.
"""

from __future__ import annotations

import numpy as np

from ..geometry.camera import validate_depth, validate_intrinsics
from ..metrics.bop import MM_PER_M, VSD_DELTA_MM, VSD_TAUS
from ..render.base import Renderer
from ..render.mesh import Mesh
from ..render.rasterizer import NumpyRasterizer


def vsd_renderer() -> Renderer:
    """The renderer of the VSD model depth: both triangle sides, no back-face culling, as the
    BOP toolkit renders (evaluation.md §6.2), so a mesh wound inward renders its near side."""
    return NumpyRasterizer(cull_backfaces=False)


def check_vsd_renderer(renderer: Renderer) -> None:
    """ValueError for a renderer that declares back-face culling (`cull_backfaces` true): it
    would render the far side of a mesh wound inward and inflate VSD."""
    if getattr(renderer, "cull_backfaces", False):
        raise ValueError(
            f"renderer: {type(renderer).__name__} culls back faces; VSD renders both sides "
            "(bop_toolkit does not cull), use eval.vsd.vsd_renderer()"
        )


def distance_map(depth_mm: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Distance of each pixel's surface point to the camera centre (H, W) float64, same units.

    `depth_mm` (H, W) holds camera z (0 = missing, stays 0); `K` (3, 3) pixels; pixel (u, v) is
    column u, row v at integer coordinates.
    """
    K = validate_intrinsics(K)
    height, width = depth_mm.shape
    u = (np.arange(width, dtype=np.float64) - K[0, 2]) / K[0, 0]
    v = (np.arange(height, dtype=np.float64) - K[1, 2]) / K[1, 1]
    ray = np.sqrt(1.0 + u[None, :] ** 2 + v[:, None] ** 2)
    return np.asarray(depth_mm, dtype=np.float64) * ray


def _visible(dist_test: np.ndarray, dist_model: np.ndarray, delta: float) -> np.ndarray:
    diff = dist_model.astype(np.float32) - dist_test.astype(np.float32)
    return ((diff <= np.float32(delta)) | (dist_test == 0)) & (dist_model > 0)


def vsd_from_depths(
    depth_est_m: np.ndarray,
    depth_gt_m: np.ndarray,
    depth_test_m: np.ndarray,
    K: np.ndarray,
    diameter_m: float,
    *,
    taus=VSD_TAUS,
    delta_mm: float = VSD_DELTA_MM,
) -> np.ndarray:
    """VSD errors (len(taus),) in [0, 1] from three depth maps (H, W) in metres (0 = none).

    Args:
      depth_est_m, depth_gt_m: rendered model depth in the estimated / GT pose.
      depth_test_m: the test image's depth (0 = missing; missing counts as visible).
      K: (3, 3) intrinsics of all three maps, pixels.
      diameter_m: object diameter (m), normalises the misalignment.
      taus: misalignment tolerances, fractions of the diameter.
      delta_mm: visibility tolerance, mm.
    """
    maps = {"depth_est_m": depth_est_m, "depth_gt_m": depth_gt_m, "depth_test_m": depth_test_m}
    for name, depth in maps.items():
        dtype = np.asarray(depth).dtype
        if not np.issubdtype(dtype, np.floating):
            raise ValueError(
                f"{name}: expected a float depth map in metres, got dtype {dtype} (convert "
                "raw sensor values with the dataset's depth_scale first)"
            )
    shape = np.asarray(depth_test_m).shape
    dists = {}
    for name, depth in maps.items():
        depth = validate_depth(np.asarray(depth, dtype=np.float64), name)
        if depth.shape != shape:
            raise ValueError(f"{name}: shape {depth.shape} does not match depth_test_m {shape}")
        dists[name] = distance_map(depth * MM_PER_M, K)
    if not (np.isfinite(diameter_m) and diameter_m > 0):
        raise ValueError(f"diameter_m: expected a positive diameter in metres, got {diameter_m}")
    dist_est, dist_gt, dist_test = dists["depth_est_m"], dists["depth_gt_m"], dists["depth_test_m"]
    visib_gt = _visible(dist_test, dist_gt, delta_mm)
    visib_est = _visible(dist_test, dist_est, delta_mm) | (visib_gt & (dist_est > 0))
    inter = visib_gt & visib_est
    union_count = int((visib_gt | visib_est).sum())
    taus = np.asarray(taus, dtype=np.float64)
    if union_count == 0:
        return np.ones(taus.shape)
    outside = union_count - int(inter.sum())
    misalign = np.abs(dist_gt[inter] - dist_est[inter]) / (diameter_m * MM_PER_M)
    costs = (misalign[None, :] >= taus[:, None]).sum(axis=1)
    return (costs + outside) / float(union_count)


def vsd_error(
    renderer: Renderer,
    mesh: Mesh,
    pose_est: np.ndarray,
    pose_gt: np.ndarray,
    depth_test_m: np.ndarray,
    K: np.ndarray,
    diameter_m: float,
    **tolerances,
) -> np.ndarray:
    """VSD errors (len(taus),) of one estimate: renders `mesh` in both poses, then compares.

    Args:
      renderer: a `Renderer` without back-face culling (`vsd_renderer()`; ValueError
        otherwise); only its depth output is used.
      mesh: the object model (metres, model frame).
      pose_est, pose_gt: (4, 4) object-to-camera poses, metres.
      depth_test_m: (H, W) test depth in metres (0 = missing); sets the render size.
      K: (3, 3) intrinsics of the test depth, pixels.
      diameter_m, tolerances (taus, delta_mm): as for `vsd_from_depths`.
    """
    check_vsd_renderer(renderer)
    height, width = np.asarray(depth_test_m).shape
    rendered = []
    for pose in (pose_est, pose_gt):
        out = renderer.render([mesh], [np.asarray(pose, np.float64)], K, int(width), int(height))
        rendered.append(out.depth)
    return vsd_from_depths(rendered[0], rendered[1], depth_test_m, K, diameter_m, **tolerances)
