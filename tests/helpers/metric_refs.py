"""Float64 numpy references of the pose metrics (metres, poses 4 x 4 object-to-camera), written
from their definitions, and the pose and camera the metric tests build their cases with."""

from __future__ import annotations

import numpy as np

from o2a_jax.geometry.pose import rotation_matrix

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])


def pose(axis=(0.0, 0.0, 1.0), angle=0.0, t=(0.0, 0.0, 0.8)) -> np.ndarray:
    """4 x 4 pose: rotation by `angle` (rad) about `axis`, translation `t` (m)."""
    T = np.eye(4)
    T[:3, :3] = rotation_matrix(np.asarray(axis, float), angle)
    T[:3, 3] = t
    return T


def project(points: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points -> (N, 2) pixels through K."""
    h = points @ K.T
    return h[:, :2] / h[:, 2:]


def transform(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 3) object points -> (N, 3) posed by 4 x 4 `pose`, in float64."""
    pose = np.asarray(pose, np.float64)
    return points @ pose[:3, :3].T + pose[:3, 3]


def add_ref(pred, gt, points) -> float:
    """ADD: the mean distance between the estimate- and GT-posed points."""
    return float(np.linalg.norm(transform(pred, points) - transform(gt, points), axis=1).mean())


def adds_ref(pred, gt, points, direction: str = "gt_to_est") -> float:
    """For each GT-posed point the mean distance to the nearest estimate-posed point (BOP adi);
    `direction="est_to_gt"` the other way round."""
    a, b = transform(gt, points), transform(pred, points)
    if direction == "est_to_gt":
        a, b = b, a
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    return float(d.min(axis=1).mean())


def vocap_ref(errors, tau: float = 0.1) -> float:
    """Exact area of the VOCap step curve (k/n on (e_(k-1), e_(k)], m/n after e_(m)) / tau."""
    e = np.sort(np.asarray(errors, np.float64))
    n = e.size
    area, prev, m = 0.0, 0.0, 0
    for k, value in enumerate(e, start=1):
        if value >= tau:
            break
        area += k / n * (value - prev)
        prev, m = value, k
    return (area + m / n * (tau - prev)) / tau


def rotation_deg_ref(pred, gt) -> float:
    """The angle (degrees) of the rotation between two poses."""
    r = np.asarray(pred)[:3, :3] @ np.asarray(gt)[:3, :3].T
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


def mssd_mm_ref(est, gt, points, syms) -> float:
    """MSSD (mm): the smallest, over the symmetries, of the largest posed-point distance."""
    e = transform(est, points)
    return 1000 * min(np.linalg.norm(e - transform(gt @ s, points), axis=1).max() for s in syms)


def mspd_ref(est, gt, points, syms) -> float:
    """MSPD (px): as MSSD on the projections through K."""
    e = project(transform(est, points))
    return min(np.linalg.norm(e - project(transform(gt @ s, points)), axis=1).max() for s in syms)
