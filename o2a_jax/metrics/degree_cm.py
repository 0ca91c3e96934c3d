"""n°m-cm accuracy (docs/evaluation.md §4) with NOCS symmetry handling.

Poses (..., 4, 4) object-to-camera in metres; a scale in the 3x3 block (NOCS `sR`) is removed by
dividing by `cbrt(det)`. Rotation error in degrees, translation error `100 ||t_est - t_gt||` in
centimetres; a pair is correct at (n, m) iff rot <= n and trans <= m (inclusive, as NOCS).

Symmetry kinds (`nocs_symmetry`), [DEF] NOCS:
* "none": plain geodesic angle;
* "y_axis": bottle, bowl, can, and mug with `handle_visibility = 0`: angle between `R_est e_y`
  and `R_gt e_y` (symmetric about the model y axis);
* "y_flip": phone, eggbox, glue: `min(theta(R_est, R_gt), theta(R_est F, R_gt))`,
  F = diag(-1, 1, -1).
"official" mode ignores the symmetry (plain angle with the cosine clipped to +-(1 - 1e-12)) and
uses the thresholds (5, 5), (10, 5), (10, 10); "default" adds the paper's 15°5cm. Host numpy,
float64.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, get_args

import numpy as np

from ..geometry.pose import remove_scale, rotation_error_deg, translation_error
from .arrays import check_rotations, pose_pair
from .mode import MetricsMode, check_mode

NocsSymmetry = Literal["none", "y_axis", "y_flip"]
NOCS_SYMMETRIES: tuple[str, ...] = get_args(NocsSymmetry)

DEFAULT_THRESHOLDS: tuple[tuple[float, float], ...] = ((5, 5), (10, 5), (15, 5), (10, 10))
OFFICIAL_THRESHOLDS: tuple[tuple[float, float], ...] = ((5, 5), (10, 5), (10, 10))
OFFICIAL_COS_EPS = 1e-12
CM_PER_M = 100.0

_Y_AXIS_CATEGORIES = frozenset({"bottle", "bowl", "can"})
_Y_FLIP_CATEGORIES = frozenset({"phone", "eggbox", "glue"})
_FLIP = np.diag([-1.0, 1.0, -1.0])


def degree_cm_thresholds(mode: MetricsMode = "default") -> tuple[tuple[float, float], ...]:
    """(degrees, cm) thresholds of the mode: 4 in "default", the official 3 in "official"."""
    return DEFAULT_THRESHOLDS if check_mode(mode) == "default" else OFFICIAL_THRESHOLDS


def degree_cm_label(degrees: float, cm: float) -> str:
    """Record / column key of a threshold pair, e.g. (5, 5) -> "5deg5cm"."""
    return f"{degrees:g}deg{cm:g}cm"


def nocs_symmetry(category: str, handle_visibility: int | bool = 1) -> NocsSymmetry:
    """NOCS symmetry kind of a category name (lower case); mug is y-symmetric without handle."""
    name = str(category).lower()
    if name in _Y_AXIS_CATEGORIES or (name == "mug" and not handle_visibility):
        return "y_axis"
    if name in _Y_FLIP_CATEGORIES:
        return "y_flip"
    return "none"


def _symmetry_per_pair(symmetry, pairs: int) -> list[str]:
    kinds = [symmetry] * pairs if isinstance(symmetry, str) else list(symmetry)
    if len(kinds) != pairs:
        raise ValueError(f"symmetry: expected one kind or {pairs} kinds, got {len(kinds)}")
    for kind in kinds:
        if kind not in NOCS_SYMMETRIES:
            raise ValueError(f"symmetry: expected kinds from {NOCS_SYMMETRIES}, got {kind!r}")
    return kinds


def _y_axis_angle_deg(R_est: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    a, b = R_est[:, :, 1], R_gt[:, :, 1]
    cos = np.sum(a * b, axis=-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def rotation_translation_errors(
    pose_est,
    pose_gt,
    *,
    symmetry: NocsSymmetry | Sequence[NocsSymmetry] = "none",
    mode: MetricsMode = "default",
) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (degrees) and translation (cm) errors, each float64 of the batch shape.

    Args:
      pose_est, pose_gt: (..., 4, 4) poses, metres (a positive uniform scale in the 3x3 block is
        removed; what remains must be a proper rotation).
      symmetry: one kind for all pairs or one per pair (flattened batch order); ignored in
        "official" mode.
      mode: "default" (NOCS symmetry handling) or "official" (plain clipped angle).
    """
    check_mode(mode)
    est, gt, batch = pose_pair(pose_est, pose_gt, rigid=False)
    kinds = _symmetry_per_pair(symmetry, est.shape[0])
    for name, poses in (("pose_est", est), ("pose_gt", gt)):
        det = np.linalg.det(poses[:, :3, :3])
        if np.any(det <= 0):
            i = int(np.argmax(det <= 0))
            raise ValueError(
                f"{name}: pose {i} (flattened): det of the 3x3 block {det[i]:.4g} <= 0"
            )
    est, gt = remove_scale(est), remove_scale(gt)
    check_rotations(est[:, :3, :3], "pose_est")
    check_rotations(gt[:, :3, :3], "pose_gt")
    R_est, R_gt = est[:, :3, :3], gt[:, :3, :3]
    trans_cm = CM_PER_M * translation_error(est, gt)
    if mode == "official":
        rot = rotation_error_deg(R_est, R_gt, eps=OFFICIAL_COS_EPS)
        return rot.reshape(batch), trans_cm.reshape(batch)
    rot = rotation_error_deg(R_est, R_gt)
    kinds = np.asarray(kinds)
    y_axis = kinds == "y_axis"
    rot[y_axis] = _y_axis_angle_deg(R_est[y_axis], R_gt[y_axis])
    flip = kinds == "y_flip"
    rot[flip] = np.minimum(rot[flip], rotation_error_deg(R_est[flip] @ _FLIP, R_gt[flip]))
    return rot.reshape(batch), trans_cm.reshape(batch)


def degree_cm_correct(
    rot_deg, trans_cm, thresholds: Sequence[tuple[float, float]]
) -> dict[str, np.ndarray]:
    """Per-pair correctness at each (n, m): `rot <= n and trans <= m` (inclusive).

    Returns {degree_cm_label(n, m): (P,) bool}, in threshold order.
    """
    rot = np.asarray(rot_deg, dtype=np.float64).reshape(-1)
    trans = np.asarray(trans_cm, dtype=np.float64).reshape(-1)
    if rot.shape != trans.shape:
        raise ValueError(f"trans_cm: expected the shape of rot_deg {rot.shape}, got {trans.shape}")
    if np.any(np.isnan(rot)) or np.any(np.isnan(trans)):
        raise ValueError("rot_deg / trans_cm: expected no NaN errors")
    return {degree_cm_label(n, m): (rot <= n) & (trans <= m) for n, m in thresholds}


def degree_cm_accuracy(
    rot_deg, trans_cm, thresholds: Sequence[tuple[float, float]]
) -> dict[str, float]:
    """Fraction of pairs correct at each (n, m) (the paper's "average precision"), in [0, 1]."""
    if np.asarray(rot_deg).size == 0:
        raise ValueError("rot_deg: expected at least one pair")
    correct = degree_cm_correct(rot_deg, trans_cm, thresholds)
    return {k: float(v.mean()) for k, v in correct.items()}
