"""Input checks shared by the point-based metrics, and running their JAX kernels on host data.

Every public metric function validates its concrete inputs here (shape, finiteness, counts)
before anything is traced, then calls a jitted kernel through `run_kernel`, which picks the
arithmetic precision and returns float64 numpy.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry.pose import bottom_row_defects, rotation_defects
from ..geometry.symmetry import ORTHONORMAL_TOL
from .mode import Precision, check_mode, check_precision

# Largest number of float elements (x 3 coordinates) one kernel step materialises: 2^22 point
# pairs are 48 MiB of float32 differences, so memory stays bounded for 20k-vertex models.
DEFAULT_CHUNK_ELEMENTS = 1 << 22


ROTATION_TOL = 1e-4
"""Max |R R^T - I| entry of a pose's rotation block (float32 poses round-trip well inside it)."""


def check_rotations(
    R: np.ndarray, name: str, item: str = "pose {i} (flattened)", tol: float = ROTATION_TOL
) -> None:
    """ValueError naming `name` and the first offending index unless every R (P, 3, 3) is a
    proper rotation (`geometry.pose.rotation_defects`: orthonormal within `tol`, det > 0; no
    shear, scale, reflection). `item` says what index i is (formatted with `i`)."""
    improper, gram, det = rotation_defects(R, tol)
    bad = np.flatnonzero(improper)
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"{name}: {item.format(i=i)}: the 3x3 block is not a proper rotation "
            f"(max |R R^T - I| = {gram[i]:.2e}, tolerance {tol:g}; det = {det[i]:.4g})"
        )


def pose_batch(
    poses, name: str, *, rigid: bool = True, item: str = "pose {i} (flattened)"
) -> tuple[np.ndarray, tuple[int, ...]]:
    """Check poses (..., 4, 4) and return them as float64 (P, 4, 4) plus the batch shape.

    Every pose needs the bottom row (0, 0, 0, 1) (`geometry.pose.bottom_row_defects`); with
    `rigid` its 3x3 block must be a proper rotation (`check_rotations`), else ValueError naming
    `name` and the first offending index (`item`, formatted with `i`).
    """
    poses = np.asarray(poses)
    if poses.ndim < 2 or poses.shape[-2:] != (4, 4):
        raise ValueError(f"{name}: expected 4x4 poses of shape (..., 4, 4), got {poses.shape}")
    if not np.issubdtype(poses.dtype, np.number) or poses.dtype == bool:
        raise ValueError(f"{name}: expected numeric poses, got dtype {poses.dtype}")
    poses = poses.astype(np.float64)
    if not np.all(np.isfinite(poses)):
        raise ValueError(f"{name}: expected finite poses")
    batch = poses.shape[:-2]
    flat = poses.reshape((-1, 4, 4))
    bottom = bottom_row_defects(flat)
    if bottom.any():
        i = int(np.argmax(bottom))
        raise ValueError(
            f"{name}: {item.format(i=i)}: bottom row {flat[i, 3].tolist()}, expected (0, 0, 0, 1)"
        )
    if rigid and flat.size:
        check_rotations(flat[:, :3, :3], name, item)
    return flat, batch


def pose_pair(
    pose_est, pose_gt, *, rigid: bool = True
) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    """Check an estimate / GT pose batch pair of equal shape; float64 (P, 4, 4) each + batch."""
    est, batch = pose_batch(pose_est, "pose_est", rigid=rigid)
    gt, batch_gt = pose_batch(pose_gt, "pose_gt", rigid=rigid)
    if batch != batch_gt:
        raise ValueError(f"pose_gt: expected the batch shape of pose_est {batch}, got {batch_gt}")
    return est, gt, batch


def model_points(points, name: str = "points") -> np.ndarray:
    """Check model points (N, 3), N >= 1, finite; return float64."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] < 1:
        raise ValueError(
            f"{name}: expected model points of shape (N, 3), N >= 1, got {points.shape}"
        )
    points = points.astype(np.float64)
    if not np.all(np.isfinite(points)):
        raise ValueError(f"{name}: expected finite model points")
    return points


def kernel_inputs(
    pose_est, pose_gt, points, mode: str, chunk_elements: int
) -> tuple[np.ndarray, np.ndarray, tuple[int, ...], np.ndarray]:
    """The checks every point-kernel metric (ADD family, MSSD, MSPD) runs first: `mode`, the
    budget `chunk_elements` (>= 1), `pose_pair` and `model_points`. Returns est, gt (P, 4, 4)
    float64, the batch shape and the points (N, 3) float64, in their input unit."""
    check_mode(mode)
    if int(chunk_elements) < 1:
        raise ValueError(f"chunk_elements: expected a positive integer, got {chunk_elements}")
    est, gt, batch = pose_pair(pose_est, pose_gt)
    return est, gt, batch, model_points(points)


def symmetry_set(sym_transforms, sym_count) -> np.ndarray:
    """Check a padded symmetry set (S, 4, 4) + count; return the valid (count, 4, 4) float64.

    Any S: the metrics need no padding. The first entry must be the identity (the convention
    of `symmetry_transforms`); every valid entry must be a proper rigid transform (rotation
    block orthonormal with det +1, bottom row (0, 0, 0, 1)), as BOP symmetries are: a
    reflection or a scale would let the metric match a mirrored or resized model.
    """
    sym = np.asarray(sym_transforms)
    if sym.ndim != 3 or sym.shape[1:] != (4, 4) or sym.shape[0] < 1:
        raise ValueError(f"sym_transforms: expected shape (S, 4, 4), S >= 1, got {sym.shape}")
    count = int(np.asarray(sym_count))
    if not 1 <= count <= sym.shape[0]:
        raise ValueError(f"sym_count: expected 1 <= count <= {sym.shape[0]}, got {count}")
    sym = sym[:count].astype(np.float64)
    if not np.allclose(sym[0], np.eye(4), atol=1e-6):  # before the row checks: the convention
        raise ValueError(f"sym_transforms: expected the identity first, got {sym[0].tolist()}")
    sym, _ = pose_batch(sym, "sym_transforms", rigid=False, item="transform {i}")
    # models_info rotations are rounded: the tolerance of geometry.symmetry's file check
    check_rotations(sym[:, :3, :3], "sym_transforms", "transform {i}", ORTHONORMAL_TOL)
    return sym


def chunk(total: int, per_item: int, budget: int) -> int:
    """Items per kernel step so that `chunk * per_item <= budget` (at least 1, at most total)."""
    return max(1, min(total, budget // max(per_item, 1)))


def run_kernel(kernel: Callable, arrays: tuple[np.ndarray, ...], precision: Precision, **static):
    """Run `kernel(*arrays, **static)` in `precision` and return its result as float64 numpy.

    "float64" enables 64-bit JAX for the call only; the jit cache keeps the two variants apart.
    """
    check_precision(precision)
    dtype = jnp.float64 if precision == "float64" else jnp.float32
    with jax.enable_x64(precision == "float64"):
        out = kernel(*(jnp.asarray(a, dtype=dtype) for a in arrays), **static)
        return np.asarray(out, dtype=np.float64)
