"""Pinhole camera: intrinsics and depth validation, back-projection, projection, crop intrinsics.

Pixel `(u, v)` = (column, row). A pixel's integer index is its coordinate: back-projection of
pixel (u, v) with depth z (metres, distance to the image plane) is `x = z K^-1 [u, v, 1]^T` in the
camera frame (evaluation.md §8.1). `K` is 3x3 in pixels, `[[fx, skew, cx], [0, fy, cy], [0, 0, 1]]`.

`backproject_depth` and `project_points` accept numpy (host pipeline; float64 math, numpy out) or
jax arrays (jit-able; jax out). Validation of values (finite, positive, invertible) happens on
concrete inputs; traced inputs are only shape-checked.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._array import array_module, finish, is_traced, prepare


def validate_intrinsics(K, name: str = "K") -> np.ndarray:
    """Check a concrete 3x3 pinhole intrinsic matrix and return it as float64 numpy.

    Raises ValueError naming `name` unless K is 3x3, finite, fx > 0, fy > 0, its last row is
    exactly [0, 0, 1], and it is invertible (condition number below 1e12).
    """
    K = np.asarray(K)
    if K.shape != (3, 3):
        raise ValueError(f"{name}: expected a 3x3 intrinsic matrix, got shape {K.shape}")
    if K.dtype == bool or not np.issubdtype(K.dtype, np.number):
        raise ValueError(f"{name}: expected a numeric 3x3 matrix, got dtype {K.dtype}")
    K = K.astype(np.float64)
    if not np.all(np.isfinite(K)):
        raise ValueError(f"{name}: expected finite entries, got {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{name}: expected fx = K[0,0] > 0 and fy = K[1,1] > 0, got {K.tolist()}")
    if not np.array_equal(K[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"{name}: expected last row [0, 0, 1], got {K[2].tolist()}")
    if K[1, 0] != 0:
        raise ValueError(f"{name}: expected K[1,0] == 0 (upper triangular), got {K[1, 0]}")
    if np.linalg.cond(K) > 1e12:
        raise ValueError(f"{name}: expected an invertible matrix, got {K.tolist()}")
    return K


def validate_depth(depth, name: str = "depth", *, allow_inf_as_missing: bool = True) -> np.ndarray:
    """Check a concrete (H, W) depth map in metres and return it with missing depth as 0.

    0 means "no depth". With `allow_inf_as_missing` (default) +-inf are also "no depth" and map
    to 0, as the synthetic FoundationPose renders use inf for background (docs/evaluation.md §8.1);
    otherwise inf is an error. NaN and negative values are always errors, as are non-floating
    dtypes (an integer depth PNG must be converted to metres first) and non-2-D shapes.

    Returns:
      (H, W) depth in the input floating dtype, every entry finite and >= 0.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"{name}: expected an (H, W) depth map, got shape {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(
            f"{name}: expected a floating depth map in metres, got dtype {depth.dtype} "
            "(convert integer depth PNGs with depth_scale / 1000 first)"
        )
    if np.isnan(depth).any():
        raise ValueError(f"{name}: contains {int(np.isnan(depth).sum())} NaN values")
    inf = np.isinf(depth)
    if inf.any():
        if not allow_inf_as_missing:
            raise ValueError(f"{name}: contains {int(inf.sum())} infinite values")
        depth = np.where(inf, 0.0, depth).astype(depth.dtype)
    if (depth < 0).any():
        raise ValueError(
            f"{name}: expected depth >= 0 m, got {int((depth < 0).sum())} negative values "
            f"(min {float(depth.min())})"
        )
    return depth


def _validate_mask(mask, shape: tuple[int, ...], name: str = "mask") -> None:
    if tuple(mask.shape) != tuple(shape):
        raise ValueError(f"{name}: shape {tuple(mask.shape)} does not match depth shape {shape}")
    if mask.dtype != bool:
        raise ValueError(f"{name}: expected a boolean mask, got dtype {mask.dtype}")


def backproject_depth(depth, K, mask=None, *, min_depth: float = 0.001):
    """Back-project a depth map into a camera-frame point map.

    Args:
      depth: (H, W) float depth in metres (distance to the image plane); 0 = no depth.
      K: (3, 3) intrinsics in pixels.
      mask: optional (H, W) bool; pixels outside it are invalid.
      min_depth: depths below this (metres) are invalid; 0.001 m is the BOP rule (EVAL. 8.1).
    Returns:
      points: (H, W, 3) float32, metres, camera frame; 0 at invalid pixels.
      valid: (H, W) bool = finite depth & depth >= min_depth & depth > 0 & mask.
    Concrete inputs are validated (`validate_depth`, `validate_intrinsics`, mask shape and dtype;
    ValueError names the argument); traced inputs are only shape-checked, and there non-finite
    or negative depth simply counts as invalid.
    """
    xp = array_module(depth, K, mask)
    if xp is np:
        depth, K = np.asarray(depth), np.asarray(K)
        mask = None if mask is None else np.asarray(mask)
    if depth.ndim != 2:
        raise ValueError(f"depth: expected an (H, W) depth map, got shape {tuple(depth.shape)}")
    if tuple(K.shape) != (3, 3):
        raise ValueError(f"K: expected a 3x3 intrinsic matrix, got shape {tuple(K.shape)}")
    if mask is not None:
        _validate_mask(mask, depth.shape)
    if not is_traced(depth):
        depth = validate_depth(depth)
        depth = jnp.asarray(depth) if xp is jnp else depth
    if not is_traced(K):
        K = validate_intrinsics(K)
    if xp is np:
        depth = depth.astype(np.float64)
        K_inv = np.linalg.inv(K)
    else:
        depth = jnp.asarray(depth, jnp.float32)
        K_inv = jnp.linalg.inv(jnp.asarray(K, jnp.float32))
    height, width = depth.shape
    v, u = xp.meshgrid(xp.arange(height), xp.arange(width), indexing="ij")
    pixels = xp.stack([u, v, xp.ones_like(u)], axis=-1).astype(depth.dtype)
    valid = xp.isfinite(depth) & (depth > 0) & (depth >= min_depth)
    if mask is not None:
        valid = valid & mask
    z = xp.where(valid, depth, 0.0)
    points = xp.einsum("ij,hwj->hwi", K_inv.astype(depth.dtype), pixels) * z[..., None]
    return points.astype(xp.float32), valid


def project_points(points, K):
    """Pinhole projection of camera-frame points (..., 3) to pixel coordinates (..., 2) (u, v).

    Points at or behind the camera (z <= 0) give non-finite or meaningless coordinates; mask
    them yourself. Numpy in, numpy out (float64 math, input float dtype); jax in, jax out.
    """
    xp, dtype, (points, K) = prepare(points, K)
    if points.ndim < 1 or points.shape[-1] != 3:
        raise ValueError(f"points: expected shape (..., 3), got {tuple(points.shape)}")
    if tuple(K.shape) != (3, 3):
        raise ValueError(f"K: expected a 3x3 intrinsic matrix, got shape {tuple(K.shape)}")
    homog = xp.einsum("ij,...j->...i", K, points)
    return finish(xp, homog[..., :2] / homog[..., 2:3], dtype)


def crop_intrinsics(K, x0: float, y0: float, crop_w: int, crop_h: int, out_size: int) -> np.ndarray:
    """Intrinsics of the window [x0, x0 + crop_w) x [y0, y0 + crop_h) resized to out_size^2.

    Derivation. The nearest-neighbour resize (OpenCV INTER_NEAREST, docs/evaluation.md §8.3) fills
    destination column j from source column `x0 + floor(j * s_x)`, `s_x = crop_w / out_size`
    (rows alike with `s_y = crop_h / out_size`). Approximating the sampled source column by
    `u = x0 + j * s_x` and substituting the projection `u = fx X/Z + skew Y/Z + cx` gives
    `j = (fx / s_x) X/Z + (skew / s_x) Y/Z + (cx - x0) / s_x`, i.e.

        K_crop = diag(1/s_x, 1/s_y, 1) @ [[1, 0, -x0], [0, 1, -y0], [0, 0, 1]] @ K.

    Back-projecting integer destination pixels with K_crop is then exact whenever s is an
    integer (or 1), and otherwise off by `frac(j * s) / s < 1` destination pixel (the sampled
    source pixel lies in (j - 1/s, j] destination pixels). The window may extend past the image
    (negative x0 for the zero-padded test crops); K_crop does not depend on the padding.

    Args:
      K: (3, 3) full-image intrinsics, pixels (validated).
      x0, y0: window origin in full-image pixels (column, row); may be negative.
      crop_w, crop_h: window size in source pixels (> 0).
      out_size: side of the square resized crop in pixels (> 0).
    Returns:
      (3, 3) float64 crop intrinsics.
    """
    K = validate_intrinsics(K)
    for name, value in (("crop_w", crop_w), ("crop_h", crop_h), ("out_size", out_size)):
        if not value > 0:
            raise ValueError(f"{name}: expected a positive size, got {value}")
    shift = np.array([[1.0, 0.0, -float(x0)], [0.0, 1.0, -float(y0)], [0.0, 0.0, 1.0]])
    scale = np.diag([out_size / crop_w, out_size / crop_h, 1.0])
    return scale @ shift @ K
