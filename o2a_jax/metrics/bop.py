"""BOP pose errors MSSD (mm) and MSPD (px), their correctness thresholds, and Average Recall.

Units (evaluation.md §1.4, 6): poses (..., 4, 4) object-to-camera in **metres**, model points (N, 3)
and symmetry transforms (S, 4, 4) in **metres** (model frame, identity first, padded + count as
produced by `o2a_jax.geometry.symmetry.symmetry_transforms`); diameters in **metres**. Both are
converted to millimetres internally: MSSD is returned in **mm**, MSPD in **pixels**.

    MSSD = min_s max_x || T_est x - T_gt S_s x ||          (mm)
    MSPD = min_s max_x || pi(T_est x) - pi(T_gt S_s x) ||  (px, pinhole K)

Correctness is strict (`e < threshold`, as BOP): MSSD thresholds `theta * d`, theta in
0.05..0.50; MSPD thresholds `theta * w / 640`, theta in 5..50 px (w = image width); VSD
`e_VSD(tau) < theta`, tau, theta in 0.05..0.50. A recall array holds the fraction of targets
correct per threshold (over all pairs); AR_X is its mean and AR the mean of the available AR_X.

"official" mode (docs/evaluation.md §6, [O2A] deviations): poses rounded to float16 and translations
multiplied by 1000 in float16 (a pair whose poses overflow float16 scores inf, a miss, §6.4;
any other non-finite error raises ValueError); only the first three rows of `points` (file
order) enter the max; MSPD thresholds not rescaled by w / 640. The official evaluator also
used the reference image's K and a 0.05 symmetry step; pass those in
(`mode.max_sym_disc_step`).

Computation: a jitted JAX kernel over pairs (`lax.map` with vmapped pair batches) and symmetries
(chunks bounded by `chunk_elements` point evaluations). "default" MSSD translates both posed
models by `-t_gt` first, so float32 errors scale with the object size (~1e-7 x size);
`precision="float64"` runs the same kernel in float64.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry.camera import project_points, validate_intrinsics
from ..geometry.pose import compose, transform_points
from .arrays import DEFAULT_CHUNK_ELEMENTS, chunk, kernel_inputs, run_kernel, symmetry_set
from .mode import OFFICIAL_VERTEX_COUNT, MetricsMode, Precision, check_mode

MM_PER_M = 1000.0
MSSD_THRESHOLDS = tuple(round(0.05 * k, 2) for k in range(1, 11))  # fractions of the diameter
MSPD_THRESHOLDS_PX = tuple(float(5 * k) for k in range(1, 11))  # px at a 640-pixel-wide image
MSPD_REFERENCE_WIDTH = 640
VSD_TAUS = MSSD_THRESHOLDS  # misalignment tolerances, fractions of the diameter
VSD_THETAS = MSSD_THRESHOLDS  # correctness thresholds on e_VSD
VSD_DELTA_MM = 15.0


@partial(jax.jit, static_argnames=("project", "sym_chunk", "pair_chunk"))
def _max_sym_distance_kernel(pose_est, pose_gt, K, points, sym, *, project, sym_chunk, pair_chunk):
    """Per pair: min over symmetries of the max over points of the posed (projected) distance.

    pose_est, pose_gt: (P, 4, 4); K: (P, 3, 3); points: (N, 3); sym: (S, 4, 4). Returns (P,).
    """

    def one_pair(args):
        est_pose, gt_pose, k = args
        est = transform_points(est_pose, points)
        if project:
            est = project_points(est, k)

        def per_symmetry(s):
            gt = transform_points(compose(gt_pose, s), points)
            if project:
                gt = project_points(gt, k)
            return jnp.max(jnp.sum(jnp.square(est - gt), axis=-1))

        return jnp.sqrt(jnp.min(jax.lax.map(per_symmetry, sym, batch_size=sym_chunk)))

    return jax.lax.map(one_pair, (pose_est, pose_gt, K), batch_size=pair_chunk)


def _official_pose_mm(poses: np.ndarray) -> np.ndarray:
    """Float16 poses with translation x 1000 computed in float16, as float64 (P, 4, 4) in mm."""
    with np.errstate(over="ignore"):  # |t| > 65.53125 m: inf, scored as a miss by the callers
        half = poses.astype(np.float16)
        half[:, :3, 3] = half[:, :3, 3] * np.float16(MM_PER_M)
    return half.astype(np.float64)


def official_pose_m(poses) -> np.ndarray:
    """The official evaluator's float16 poses (translation scaled to mm in float16), back in
    metres as float64 (P, 4, 4): what the official code feeds MSSD, MSPD and VSD."""
    poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    out = _official_pose_mm(poses)
    out[:, :3, 3] /= MM_PER_M
    return out


def _pose_mm(poses: np.ndarray) -> np.ndarray:
    out = poses.copy()
    out[:, :3, 3] *= MM_PER_M
    return out


def _intrinsics_batch(K, pairs: int) -> np.ndarray:
    K = np.asarray(K)
    if K.shape == (3, 3):
        return np.broadcast_to(validate_intrinsics(K), (pairs, 3, 3))
    if K.shape != (pairs, 3, 3):
        raise ValueError(f"K: expected shape (3, 3) or ({pairs}, 3, 3), got {K.shape}")
    return np.stack([validate_intrinsics(k, f"K[{i}]") for i, k in enumerate(K)])


def _bop_error(
    pose_est,
    pose_gt,
    points,
    sym_transforms,
    sym_count,
    K,
    *,
    project,
    mode,
    precision,
    chunk_elements,
) -> np.ndarray:
    est, gt, batch, points = kernel_inputs(pose_est, pose_gt, points, mode, chunk_elements)
    points = points * MM_PER_M
    sym = symmetry_set(sym_transforms, sym_count)
    sym[:, :3, 3] *= MM_PER_M
    pairs = est.shape[0]
    K = _intrinsics_batch(K, pairs) if project else np.broadcast_to(np.eye(3), (pairs, 3, 3))
    if pairs == 0:
        return np.zeros(batch)
    overflow = np.zeros(pairs, bool)
    if mode == "official":
        est, gt = _official_pose_mm(est), _official_pose_mm(gt)
        points = points[:OFFICIAL_VERTEX_COUNT]
        overflow = ~(np.isfinite(est).all(axis=(1, 2)) & np.isfinite(gt).all(axis=(1, 2)))
        est[overflow], gt[overflow] = np.eye(4), np.eye(4)  # kernel-safe; scored as a miss
    else:
        est, gt = _pose_mm(est), _pose_mm(gt)
        if not project:
            shift = gt[:, :3, 3].copy()
            est[:, :3, 3] -= shift
            gt[:, :3, 3] -= shift
    plane = np.zeros(pairs, bool)
    if project:
        _check_gt_in_front(gt, points, overflow, chunk_elements)
        plane = min_z(est, points, chunk_elements, absolute=True) < CAMERA_PLANE_MM
    n = points.shape[0]
    sym_chunk = chunk(sym.shape[0], n, chunk_elements)
    pair_chunk = chunk(pairs, sym_chunk * n, chunk_elements)
    out = run_kernel(
        _max_sym_distance_kernel,
        (est, gt, K, points, sym),
        precision,
        project=project,
        sym_chunk=sym_chunk,
        pair_chunk=pair_chunk,
    )
    return _misses_as_inf(out, overflow, plane).reshape(batch)


CAMERA_PLANE_MM = 1e-3
"""An estimate with a model point closer than this to the camera plane (|z| < 1 micron) may
project to inf / NaN (x / 0): such a non-finite MSPD is a miss."""


def _misses_as_inf(out: np.ndarray, overflow: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """`out` (P,) with inf for the pairs that are misses: a float16 overflow [O2A] (the official
    evaluator's NaN fails every threshold) and a non-finite error of an estimate on the camera
    plane. Any other non-finite error is a bug, not a miss: ValueError."""
    bad = ~np.isfinite(out) & ~overflow & ~plane
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(
            f"pair {i} (flattened): non-finite error {out[i]} from finite, checked inputs "
            "(neither a float16 overflow nor an estimate on the camera plane)"
        )
    return np.where(overflow | (plane & ~np.isfinite(out)), np.inf, out)


def min_z(poses_mm, points_mm, chunk_elements: int, *, absolute: bool = False) -> np.ndarray:
    """(P,) the smallest camera z (or |z|) of the posed model points, in their unit (mm here);
    pairs taken in chunks of at most `chunk_elements` point evaluations (memory bound). Also the
    readers' open-time GT check (`data.readers.validate.check_in_front`)."""
    step = chunk(poses_mm.shape[0], points_mm.shape[0], chunk_elements)
    parts = []
    for i in range(0, poses_mm.shape[0], step):
        z = points_mm @ poses_mm[i : i + step, 2, :3].T + poses_mm[i : i + step, 2, 3]
        parts.append((np.abs(z) if absolute else z).min(axis=0))
    return np.concatenate(parts)


def _check_gt_in_front(gt_mm, points_mm, skip: np.ndarray, chunk_elements: int) -> None:
    """ValueError unless every GT-posed model point (the ones MSPD projects) has camera z > 0;
    pairs marked in `skip` (float16 overflow, already a miss) are not checked."""
    z = min_z(gt_mm, points_mm, chunk_elements)
    behind = (z <= 0) & ~skip
    if behind.any():
        i = int(np.argmax(behind))
        raise ValueError(
            f"pose_gt: pose {i} (flattened) puts model points at or behind the camera plane "
            f"(min z = {z[i] / MM_PER_M:.4g} m); MSPD projects the GT-posed model, which "
            "must lie in front of the camera"
        )


def mssd_error(
    pose_est,
    pose_gt,
    points,
    sym_transforms,
    sym_count,
    *,
    mode: MetricsMode = "default",
    precision: Precision = "float32",
    chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
) -> np.ndarray:
    """MSSD in millimetres.

    Args:
      pose_est, pose_gt: object-to-camera poses (..., 4, 4), metres, equal batch shapes.
      points: (N, 3) model points (all vertices, file order), metres, model frame.
      sym_transforms: (S, 4, 4) symmetry transforms, metres, model frame, identity first
        (entries past `sym_count` are padding and ignored).
      sym_count: number of valid symmetries (>= 1).
      mode: "default" ([DEF]) or "official" (float16 poses, first three vertices).
      precision: "float32" or "float64" kernel arithmetic.
      chunk_elements: the most point evaluations one kernel step holds (memory bound).
    Returns:
      float64 numpy of the batch shape, mm; inf for a pair whose poses overflow float16 in
      "official" mode (a translation component beyond 65.53125 m, evaluation.md §6.4: a miss).
    """
    return _bop_error(
        pose_est,
        pose_gt,
        points,
        sym_transforms,
        sym_count,
        None,
        project=False,
        mode=mode,
        precision=precision,
        chunk_elements=chunk_elements,
    )


def mspd_error(
    pose_est,
    pose_gt,
    points,
    K,
    sym_transforms,
    sym_count,
    *,
    mode: MetricsMode = "default",
    precision: Precision = "float32",
    chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
) -> np.ndarray:
    """MSPD in pixels.

    Args:
      pose_est, pose_gt, points, sym_transforms, sym_count, mode, precision, chunk_elements:
        as for `mssd_error`.
      K: (3, 3) or (P, 3, 3) pinhole intrinsics, pixels (P = number of pairs, batch flattened).
        The official evaluator passed the reference image's K.
    Returns:
      float64 numpy of the batch shape, pixels (inf for a pair whose estimate puts a point
      on the camera plane, or whose poses overflow float16 in "official" mode: a miss).
    Raises:
      ValueError: a GT pose that puts a model point at or behind the camera (z <= 0).
    """
    return _bop_error(
        pose_est,
        pose_gt,
        points,
        sym_transforms,
        sym_count,
        K,
        project=True,
        mode=mode,
        precision=precision,
        chunk_elements=chunk_elements,
    )


def _errors_1d(errors, name: str) -> np.ndarray:
    errors = np.asarray(errors, dtype=np.float64)
    if errors.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D array of per-pair errors, got {errors.shape}")
    if np.any(np.isnan(errors)) or np.any(errors < 0):
        raise ValueError(f"{name}: expected non-negative errors (inf allowed), got NaN or < 0")
    return errors


def mssd_thresholds_mm(diameter_m) -> np.ndarray:
    """MSSD thresholds (..., 10) in mm for diameters (...) in metres: `theta * d * 1000`."""
    d = np.asarray(diameter_m, dtype=np.float64)
    if np.any(~np.isfinite(d)) or np.any(d <= 0):
        raise ValueError(f"diameter_m: expected positive finite diameters in metres, got {d}")
    return d[..., None] * MM_PER_M * np.asarray(MSSD_THRESHOLDS)


def mspd_thresholds_px(image_width: int, *, mode: MetricsMode = "default") -> np.ndarray:
    """MSPD thresholds (10,) px: `theta * w / 640` ("default") or `theta` ("official")."""
    check_mode(mode)
    if int(image_width) <= 0:
        raise ValueError(f"image_width: expected a positive pixel count, got {image_width}")
    scale = int(image_width) / MSPD_REFERENCE_WIDTH if mode == "default" else 1.0
    return np.asarray(MSPD_THRESHOLDS_PX) * scale


def mssd_correct(errors_mm, diameters_m) -> np.ndarray:
    """(P, 10) bool: `MSSD < theta * d` (strict) for per-pair errors (mm) and diameters (m).

    `diameters_m` is a scalar (one object) or (P,).
    """
    errors = _errors_1d(errors_mm, "errors_mm")
    d = np.asarray(diameters_m, dtype=np.float64)
    if d.shape not in ((), errors.shape):
        raise ValueError(f"diameters_m: expected a scalar or shape {errors.shape}, got {d.shape}")
    return errors[:, None] < mssd_thresholds_mm(np.broadcast_to(d, errors.shape))


def mspd_correct(errors_px, image_width: int, *, mode: MetricsMode = "default") -> np.ndarray:
    """(P, 10) bool: `MSPD < threshold` (strict) at `mspd_thresholds_px(image_width, mode)`."""
    errors = _errors_1d(errors_px, "errors_px")
    return errors[:, None] < mspd_thresholds_px(image_width, mode=mode)[None, :]


def vsd_correct(vsd_errors) -> np.ndarray:
    """(P, n_tau, 10) bool: `e_VSD(tau) < theta` for per-pair VSD errors (P, n_tau) in [0, 1]."""
    e = np.asarray(vsd_errors, dtype=np.float64)
    if e.ndim != 2 or e.shape[1] != len(VSD_TAUS):
        raise ValueError(f"vsd_errors: expected shape (P, {len(VSD_TAUS)}), got {e.shape}")
    if np.any(np.isnan(e)) or np.any(e < 0) or np.any(e > 1):
        raise ValueError("vsd_errors: expected values in [0, 1]")
    return e[:, :, None] < np.asarray(VSD_THETAS)[None, None, :]


def recalls(correct) -> np.ndarray:
    """Per-threshold recall: the mean over pairs (axis 0) of a (P, ...) correctness array."""
    correct = np.asarray(correct)
    if correct.ndim < 2 or correct.shape[0] == 0:
        raise ValueError(f"correct: expected (P, thresholds...) with P >= 1, got {correct.shape}")
    return correct.astype(np.float64).mean(axis=0)


@dataclass(frozen=True)
class AverageRecall:
    """AR and its parts (fractions in [0, 1]); a part is None when its recalls were not given.

    `components` names the parts averaged into `ar`, in the order vsd, mssd, mspd; `mode` is
    the metric mode the recalls were computed in.
    """

    mode: MetricsMode
    ar: float
    ar_vsd: float | None
    ar_mssd: float | None
    ar_mspd: float | None
    components: tuple[str, ...]

    def to_dict(self) -> dict:
        return {
            "mode": self.mode,
            "ar": self.ar,
            "ar_vsd": self.ar_vsd,
            "ar_mssd": self.ar_mssd,
            "ar_mspd": self.ar_mspd,
            "components": list(self.components),
        }


def _recall_mean(value, name: str, size: int) -> float | None:
    if value is None:
        return None
    r = np.asarray(value, dtype=np.float64)
    if r.size != size:
        raise ValueError(f"{name}: expected {size} per-threshold recalls, got shape {r.shape}")
    if np.any(np.isnan(r)) or np.any(r < 0) or np.any(r > 1):
        raise ValueError(f"{name}: expected recalls in [0, 1]")
    return float(r.mean())


def average_recall(*, mode: MetricsMode, vsd=None, mssd=None, mspd=None) -> AverageRecall:
    """AR over the available errors: the mean of AR_VSD, AR_MSSD, AR_MSPD that are given.

    Args:
      mode: the metric mode the recalls were computed in (recorded in the result).
      vsd: (10, 10) or (100,) recalls over (tau, theta) (`recalls(vsd_correct(...))`), or None.
      mssd: (10,) recalls at `MSSD_THRESHOLDS` (`recalls(mssd_correct(...))`), or None.
      mspd: (10,) recalls at the MSPD thresholds (`recalls(mspd_correct(...))`), or None.
    Returns:
      AverageRecall; each AR_X is the mean of its recalls, `ar` the mean of the given AR_X
      (BOP's AR = (AR_VSD + AR_MSSD + AR_MSPD) / 3 when all three are given).
    """
    check_mode(mode)
    parts = {
        "vsd": _recall_mean(vsd, "vsd", len(VSD_TAUS) * len(VSD_THETAS)),
        "mssd": _recall_mean(mssd, "mssd", len(MSSD_THRESHOLDS)),
        "mspd": _recall_mean(mspd, "mspd", len(MSPD_THRESHOLDS_PX)),
    }
    given = tuple(k for k, v in parts.items() if v is not None)
    if not given:
        raise ValueError("average_recall: expected at least one of vsd, mssd, mspd")
    ar = float(np.mean([parts[k] for k in given]))
    return AverageRecall(mode, ar, parts["vsd"], parts["mssd"], parts["mspd"], given)
