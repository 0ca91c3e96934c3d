"""The renderer contract: a `Renderer` protocol, its `RenderOutput`, the `Light` and the pixel
convention shared by the whole project.

Pixel convention (used by rendering, back-projection, crops and metrics alike): integer pixel
coordinates are pixel *centres*. Column `u` and row `v` of an image hold the sample at image
point (u, v); the pixel covers [u - 0.5, u + 0.5) x [v - 0.5, v + 0.5). A camera point
(x, y, z), z > 0, projects to u = fx x / z + cx, v = fy y / z + cy and lands in pixel
(round(u), round(v)); conversely the pixel at integer (u, v) with depth z back-projects to
x = z K^-1 [u, v, 1]^T exactly (the renderer samples the surface at that ray). The camera looks
along +z with x right and y down (OpenCV).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .mesh import Mesh


@dataclass(frozen=True)
class Light:
    """Directional light for Lambertian shading.

    direction: (3,) unit vector in the camera frame pointing from the surface towards the light
        (e.g. (0, 0, -1) = light at the camera).
    ambient, diffuse: intensities; shaded colour = albedo * (ambient + diffuse * max(0, n . l)),
        clipped to [0, 1].
    """

    direction: tuple[float, float, float] = (0.0, 0.0, -1.0)
    ambient: float = 0.35
    diffuse: float = 0.65

    def unit_direction(self) -> np.ndarray:
        d = np.asarray(self.direction, dtype=np.float64)
        n = np.linalg.norm(d)
        if d.shape != (3,) or not np.isfinite(n) or n == 0.0:
            raise ValueError(f"Light.direction: expected a non-zero 3-vector, got {self.direction}")
        return d / n


@dataclass(frozen=True)
class RenderOutput:
    """rgb: (H, W, 3) uint8 (0 on background); depth: (H, W) float32, metres, distance to the
    image plane (camera z), 0 on background; instance: (H, W) int32, index into the rendered mesh
    list of the visible surface, -1 on background."""

    rgb: np.ndarray
    depth: np.ndarray
    instance: np.ndarray


class Renderer(Protocol):
    """Renders meshes in poses with one pinhole camera (pixel convention: module docstring)."""

    def render(
        self,
        meshes: list[Mesh],
        poses: list[np.ndarray],
        K: np.ndarray,
        width: int,
        height: int,
        light: Light | None = None,
    ) -> RenderOutput:
        """meshes[i] is placed by poses[i] ((4, 4) object -> camera, metres; rigid, or rigid
        times a uniform scale); K (3, 3) px; light None = the default `Light()`."""
        ...


def check_render_args(meshes, poses, K, width, height) -> tuple[list[np.ndarray], np.ndarray]:
    """Validate renderer arguments; return float64 poses and K (raise ValueError naming the arg)."""
    if not isinstance(width, int | np.integer) or not isinstance(height, int | np.integer):
        raise ValueError(f"width/height: expected integers, got {width!r}, {height!r}")
    if width < 1 or height < 1:
        raise ValueError(f"width/height: expected >= 1, got {width}x{height}")
    if len(meshes) != len(poses):
        raise ValueError(f"poses: expected one per mesh ({len(meshes)}), got {len(poses)}")
    for i, m in enumerate(meshes):
        if not isinstance(m, Mesh):
            raise ValueError(f"meshes[{i}]: expected a Mesh, got {type(m).__name__}")
    out = []
    for i, p in enumerate(poses):
        p = np.asarray(p, dtype=np.float64)
        if p.shape != (4, 4) or not np.all(np.isfinite(p)):
            raise ValueError(f"poses[{i}]: expected a finite (4, 4) matrix, got shape {p.shape}")
        out.append(p)
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K: expected finite (3, 3) intrinsics with fx, fy > 0, got {K}")
    return out, K
