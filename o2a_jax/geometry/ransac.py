"""Robust rigid / similarity fitting: RANSAC over Umeyama hypotheses, fully jitted and vmap-able.

`ransac_umeyama` is the solver the port uses; `official_estimate_rigid` reproduces the official
One2Any solver (evaluation.md §8.6), defects included, as a parity option. Both take static-shape
(padded) correspondences with a validity mask, and draw hypotheses from valid points only.

Speed: all hypotheses are scored at once. With per-point features
`f_n = [vec(t_n s_n^T), s_n, t_n, |s_n|^2]` (16 numbers, target t_n, source s_n, both centred)
the squared residual of hypothesis `(A, b)` (`A = c R`) is
`|t_n|^2 + f_n . [-2 vec(A), 2 A^T b, -2 b, c^2] + |b|^2`: one (N, 16) x (16, K) matrix product
instead of K transformed copies of the cloud.
"""

from __future__ import annotations

import functools
import inspect
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .umeyama import RANK_TOL, fit_from_moments, umeyama

DEFAULT_RELATIVE_THRESHOLD = 0.1
"""Default inlier threshold as a fraction of the object size (largest bbox extent of the valid
source points, or `scale_reference`): 1 cm for a 10 cm object. Residual norms of good
correspondences follow a Maxwell law with the per-axis noise sigma (depth noise and ROC-prediction
error, 2-3 mm): 1 cm is 3.3 sigma at 3 mm and keeps ~97 % of them, so the refit averages over
almost all good points without bias, while gross outliers (background, wrong part) fall outside;
a tighter threshold keeps a biased subset (benchmarks/README.md, "Figures behind library
choices")."""

THRESHOLD_MODES = ("relative", "absolute")

DEFAULT_REFIT_ITERATIONS = 3
"""Local optimisation after RANSAC: refit on the inliers, recompute the inliers under the refit
pose, repeat. One round inherits the bias of the noisy 5-point winner's inlier set (about 1 degree
at 3 mm noise); three rounds converge to the all-inlier fit."""

OFFICIAL_ITERATIONS = 100
OFFICIAL_SAMPLE_SIZE = 5
OFFICIAL_MIN_POINTS = 5
OFFICIAL_MIN_INLIER_RATIO = 0.1
_OFFICIAL_INITIAL_RESIDUAL = 1e10


class RansacFit(NamedTuple):
    """Result of `ransac_umeyama` / `official_estimate_rigid` (leading batch dims if batched).

    pose: (..., 4, 4) float32, maps source to target (`target ~ s R source + t`); identity when
      invalid.
    scale: (...) s (1 for rigid fits).
    inlier_ratio: (...) inliers / valid points.
    inlier_mask: (..., N) bool inliers (see each function for which pose they refer to).
    valid: (...) bool, False for degenerate input or a failed solve.
    """

    pose: jax.Array
    scale: jax.Array
    inlier_ratio: jax.Array
    inlier_mask: jax.Array
    valid: jax.Array


def _check_inputs(source, target, valid, batched: bool) -> None:
    want = 3 if batched else 2
    prefix = "(B, N, 3)" if batched else "(N, 3)"
    if source.ndim != want or source.shape[-1] != 3:
        raise ValueError(f"source: expected shape {prefix}, got {tuple(source.shape)}")
    if tuple(target.shape) != tuple(source.shape):
        raise ValueError(
            f"target: shape {tuple(target.shape)} does not match source {tuple(source.shape)}"
        )
    if tuple(valid.shape) != tuple(source.shape[:-1]) or valid.dtype != bool:
        raise ValueError(
            f"valid: expected bool of shape {tuple(source.shape[:-1])}, got {valid.dtype} "
            f"{tuple(valid.shape)}"
        )


def _check_options(num_hypotheses, sample_size, inlier_threshold, threshold_mode) -> None:
    if not (isinstance(num_hypotheses, int) and num_hypotheses >= 1):
        raise ValueError(f"num_hypotheses: expected a positive int, got {num_hypotheses!r}")
    if not (isinstance(sample_size, int) and sample_size >= 3):
        raise ValueError(f"sample_size: expected an int >= 3, got {sample_size!r}")
    if threshold_mode not in THRESHOLD_MODES:
        raise ValueError(
            f"threshold_mode: expected one of {THRESHOLD_MODES}, got {threshold_mode!r}"
        )
    if isinstance(inlier_threshold, int | float) and not inlier_threshold > 0:
        raise ValueError(f"inlier_threshold: expected > 0, got {inlier_threshold!r}")


def _centred(source, target, valid):
    """Valid-point means and centred clouds (invalid points set to 0)."""
    count = jnp.maximum(jnp.sum(valid), 1)
    mask = valid[:, None]
    mu_s = jnp.sum(jnp.where(mask, source, 0.0), axis=0) / count
    mu_t = jnp.sum(jnp.where(mask, target, 0.0), axis=0) / count
    return mu_s, mu_t, jnp.where(mask, source - mu_s, 0.0), jnp.where(mask, target - mu_t, 0.0)


def _sample_ranks(key, n_valid, num: int, size: int, replace: bool):
    """(num, size) int32 ranks in [0, n_valid), uniformly drawn.

    Without `replace` each row is a uniform random subset (Floyd's algorithm: for
    j = n - size .. n - 1 draw r in [0, j] and take j instead if r was already taken); with
    `replace`, or if n_valid < size, ranks are drawn independently with replacement.
    """
    u = jax.random.uniform(key, (num, size))
    with_repl = jnp.minimum(jnp.floor(u * n_valid), n_valid - 1).astype(jnp.int32)
    if replace:
        return with_repl
    chosen = []
    for step in range(size):
        top = n_valid - size + step
        rank = jnp.minimum(jnp.floor(u[:, step] * (top + 1)), top).astype(jnp.int32)
        taken = functools.reduce(jnp.logical_or, [rank == c for c in chosen], rank < 0)
        chosen.append(jnp.where(taken, top, rank))
    distinct = jnp.stack(chosen, axis=-1)
    return jnp.where(n_valid >= size, distinct, jnp.maximum(with_repl, 0))


def _ranks_to_indices(valid, ranks):
    """Index of the (rank+1)-th valid point (ranks (K, m) -> indices (K, m))."""
    cum = jnp.cumsum(valid.astype(jnp.int32))
    return jnp.searchsorted(cum, ranks + 1, side="left").astype(jnp.int32)


def _matmul_precision():
    """Full float32 for the residual matrix product: GPUs default to TF32 (10-bit mantissa), whose
    ~1e-3 relative error on (0.1 m)^2 terms rivals a squared threshold of (3 mm)^2; on CPU the
    default already is float32 and HIGHEST only selects a slower kernel."""
    return None if jax.default_backend() == "cpu" else jax.lax.Precision.HIGHEST


def _features(src_c, tgt_c, valid):
    """Per-point features (N, 16) = [vec(t s^T), s, t, |s|^2] and constants (N,) = |t|^2, +inf
    at invalid points (whose residuals then never pass a threshold). Inputs centred, 0 off-mask.
    """
    outer = (tgt_c[:, :, None] * src_c[:, None, :]).reshape(-1, 9)
    sq_s = jnp.sum(src_c * src_c, axis=-1, keepdims=True)
    features = jnp.concatenate([outer, src_c, tgt_c, sq_s], axis=-1)
    return features, jnp.where(valid, jnp.sum(tgt_c * tgt_c, axis=-1), jnp.inf)


def _coefficients(linear, trans, scale_sq):
    """Coefficients (..., 16) and offsets (...,) with |t - A s - b|^2 = f . coef + |t|^2 + offset
    for A = linear (..., 3, 3) a rotation times sqrt(scale_sq), b = trans (..., 3)."""
    atb = jnp.einsum("...ij,...i->...j", linear, trans)
    flat = linear.reshape(linear.shape[:-2] + (9,))
    coef = jnp.concatenate([-2.0 * flat, 2.0 * atb, -2.0 * trans, scale_sq[..., None]], axis=-1)
    return coef, jnp.sum(trans * trans, axis=-1)


SCORE_CHUNK = 512
"""Points per block when scoring hypotheses: the (K, 512) residual block stays in cache between
the product and its two reductions instead of a (K, N) array going through memory
(benchmarks/README.md, "RANSAC on CPU")."""


def _hypothesis_residuals(features, const, linear, trans, scale_sq):
    """Squared residuals (K, N) of K hypotheses, one (K, 16) x (16, N) matrix product."""
    coef, offset = _coefficients(linear, trans, scale_sq)
    sq = jnp.einsum("kf,nf->kn", coef, features, precision=_matmul_precision())
    return sq + const[None, :] + offset[:, None]


def _score_hypotheses(features, const, linear, trans, scale_sq, thr_sq):
    """Inlier counts (K,) (float, exact below 2^24) and inlier residual sums (K,), computed
    block-wise over the points (SCORE_CHUNK); invalid points (const = inf) never count."""
    n = features.shape[0]
    blocks = -(-n // SCORE_CHUNK)
    pad = blocks * SCORE_CHUNK - n
    features = jnp.pad(features, ((0, pad), (0, 0))).reshape(blocks, -1, features.shape[-1])
    const = jnp.pad(const, (0, pad), constant_values=jnp.inf).reshape(blocks, -1)

    def block(totals, inputs):
        sq = _hypothesis_residuals(*inputs, linear, trans, scale_sq)
        inliers = sq < thr_sq
        # float sums: much faster than integer reductions on XLA CPU
        count = jnp.sum(jnp.where(inliers, 1.0, 0.0), axis=-1)
        resid = jnp.sum(jnp.where(inliers, sq, 0.0), axis=-1)
        return (totals[0] + count, totals[1] + resid), None

    zeros = jnp.zeros(linear.shape[0], features.dtype)
    return jax.lax.scan(block, (zeros, zeros), (features, const))[0]


def _pose_residuals(features, const, pose, scale):
    """Squared residuals (N,) of one pose (4, 4) with scale s (its 3x3 block is s R)."""
    coef, offset = _coefficients(pose[:3, :3], pose[:3, 3], scale**2)
    return features @ coef + const + offset


def _moments_from_features(features, weights):
    """`weighted_moments` from features: one weighted sum over the points (..., N) -> moments.

    The clouds are centred on the valid-point means, so E[t s^T] - mu_t mu_s^T loses little
    precision."""
    total = jnp.sum(weights, axis=-1)
    sums = jnp.einsum("...n,...nf->...f", weights, features) / jnp.maximum(total, 1e-30)[..., None]
    mu_s, mu_t = sums[..., 9:12], sums[..., 12:15]
    cov = sums[..., :9].reshape(sums.shape[:-1] + (3, 3)) - mu_t[..., :, None] * mu_s[..., None, :]
    var_s = sums[..., 15] - jnp.sum(mu_s * mu_s, axis=-1)
    return mu_s, mu_t, cov, var_s, jnp.sum(weights > 0, axis=-1)


def sample_hypothesis_indices(key, valid, num_hypotheses: int, sample_size: int, *, replace=False):
    """Indices (num_hypotheses, sample_size) int32 of valid points, as RANSAC draws them.

    Uniform over the valid points of `valid` (N,) bool; distinct within a hypothesis unless
    `replace` or fewer than `sample_size` points are valid. `ransac_umeyama` with the same key
    uses exactly these samples (handy for reference implementations and benchmarks).
    """
    ranks = _sample_ranks(key, jnp.sum(valid), num_hypotheses, sample_size, replace)
    return _ranks_to_indices(valid, ranks)


def _hypotheses(key, features, valid, num, size, replace, with_scale, rank_tol):
    """Umeyama fits (batch K) of `num` samples of `size` valid points (centred frames)."""
    idx = sample_hypothesis_indices(key, valid, num, size, replace=replace)
    sample = features[idx]  # (K, m, 16)
    moments = _moments_from_features(sample, jnp.ones(idx.shape, features.dtype))
    return fit_from_moments(*moments, with_scale=with_scale, rank_tol=rank_tol)


def _uncentre(linear, trans, mu_s, mu_t):
    """Pose in the original frames from a fit between centred clouds."""
    top = jnp.concatenate([linear, (trans + mu_t - linear @ mu_s)[:, None]], axis=-1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]], linear.dtype)], axis=0)


def _object_size(source, valid):
    lo = jnp.min(jnp.where(valid[:, None], source, jnp.inf), axis=0)
    hi = jnp.max(jnp.where(valid[:, None], source, -jnp.inf), axis=0)
    return jnp.where(jnp.any(valid), jnp.max(hi - lo), 0.0)


def _invalid(fit: RansacFit) -> RansacFit:
    keep = fit.valid
    eye = jnp.eye(4, dtype=fit.pose.dtype)
    return RansacFit(
        jnp.where(keep, fit.pose, eye),
        jnp.where(keep, fit.scale, 1.0),
        jnp.where(keep, fit.inlier_ratio, 0.0),
        fit.inlier_mask & keep,
        keep,
    )


class _Static(NamedTuple):
    """`_ransac_impl`'s static options (hashable: one compiled program per value)."""

    num_hypotheses: int
    sample_size: int
    threshold_mode: str
    with_scale: bool
    refit_iterations: int


@functools.partial(jax.jit, static_argnames=("static",))
def _ransac_impl(key, source, target, valid, inlier_threshold, scale_reference, *, static):
    num_hypotheses, sample_size, threshold_mode, with_scale, refit_iterations = static
    dtype = jnp.result_type(source, target, jnp.float32)
    source, target = source.astype(dtype), target.astype(dtype)
    valid = valid & jnp.all(jnp.isfinite(source), -1) & jnp.all(jnp.isfinite(target), -1)
    n_valid = jnp.sum(valid)
    mu_s, mu_t, src_c, tgt_c = _centred(source, target, valid)
    if threshold_mode == "relative":
        size = _object_size(source, valid) if scale_reference is None else scale_reference
        threshold = inlier_threshold * size
    else:
        threshold = inlier_threshold
    thr_sq = jnp.asarray(threshold, dtype) ** 2

    features, const = _features(src_c, tgt_c, valid)
    hyp = _hypotheses(
        key, features, valid, num_hypotheses, sample_size, False, with_scale, RANK_TOL
    )
    counts, resid = _score_hypotheses(
        features, const, hyp.pose[:, :3, :3], hyp.pose[:, :3, 3], hyp.scale**2, thr_sq
    )
    counts = jnp.where(hyp.valid, counts, -1.0)
    best_count = jnp.max(counts)
    best = jnp.argmin(jnp.where(counts == best_count, resid, jnp.inf))

    def refit_round(_, carry):
        pose, scale = carry
        weights = jnp.where(_pose_residuals(features, const, pose, scale) < thr_sq, 1.0, 0.0)
        fit = fit_from_moments(*_moments_from_features(features, weights), with_scale=with_scale)
        return jnp.where(fit.valid, fit.pose, pose), jnp.where(fit.valid, fit.scale, scale)

    best_pose, best_scale = jax.lax.fori_loop(
        0, refit_iterations, refit_round, (hyp.pose[best], hyp.scale[best])
    )
    linear, trans = best_pose[:3, :3], best_pose[:3, 3]
    inlier_mask = _pose_residuals(features, const, best_pose, best_scale) < thr_sq
    n_in = jnp.sum(inlier_mask)
    ok = (n_valid >= 3) & hyp.valid[best] & (best_count >= 3) & (n_in >= 3)
    fit = RansacFit(
        _uncentre(linear, trans, mu_s, mu_t),
        best_scale,
        n_in / jnp.maximum(n_valid, 1),
        inlier_mask,
        ok,
    )
    return _invalid(fit)


def ransac_umeyama(
    key,
    source,
    target,
    valid,
    *,
    num_hypotheses: int = 100,
    sample_size: int = 5,
    inlier_threshold: float = DEFAULT_RELATIVE_THRESHOLD,
    threshold_mode: str = "relative",
    scale_reference=None,
    with_scale: bool = False,
    refit: bool = True,
    refit_iterations: int = DEFAULT_REFIT_ITERATIONS,
) -> RansacFit:
    """RANSAC over Umeyama fits: `target ~ s R source + t` robust to gross outliers.

    Each of `num_hypotheses` hypotheses fits `sample_size` distinct valid correspondences
    (with replacement only if fewer valid points exist). A point is an inlier of a hypothesis if
    `|target - T source| < threshold`; the hypothesis with most inliers wins (ties: lowest sum
    of squared inlier residuals); with `refit`, Umeyama is refit on its inliers and the inliers
    re-selected under the refit pose, `refit_iterations` times (a refit is kept only if valid).
    Jitted; works inside `jit` / `vmap` (see `batched_ransac_umeyama`).

    Args:
      key: a jax PRNG key.
      source, target: (N, 3) corresponding points, metres (source e.g. P-hat = S^-1 (Y - 0.5) in
        the reference camera, target the query point map).
      valid: (N,) bool; invalid (padding) points are never drawn nor counted, and may hold
        garbage. Non-finite points count as invalid.
      num_hypotheses, sample_size: RANSAC budget (static).
      inlier_threshold: metres ("absolute") or a fraction of the object size ("relative",
        default DEFAULT_RELATIVE_THRESHOLD, whose docstring says why 0.1).
      threshold_mode: "relative" or "absolute".
      scale_reference: object size (metres) for "relative"; default the largest bounding-box
        extent of the valid source points. Passing the reference's extent (1 / (1.1 S[0,0]))
        or the diameter makes the threshold independent of the query's visible part.
      with_scale: fit a similarity instead of a rigid transform.
      refit: refit on the winning hypothesis' inliers (else return the winning hypothesis).
      refit_iterations: refit rounds (static; see DEFAULT_REFIT_ITERATIONS).
    Returns:
      RansacFit; `inlier_mask` / `inlier_ratio` refer to the returned pose. valid is False
      (identity pose, ratio 0) with fewer than 3 valid points, degenerate (collinear) samples
      only, or fewer than 3 inliers.
    """
    source, target, valid = jnp.asarray(source), jnp.asarray(target), jnp.asarray(valid)
    _check_inputs(source, target, valid, batched=False)
    _check_options(num_hypotheses, sample_size, inlier_threshold, threshold_mode)
    static = _Static(
        num_hypotheses, sample_size, threshold_mode, with_scale, refit_iterations if refit else 0
    )
    return _ransac_impl(
        key, source, target, valid, inlier_threshold, scale_reference, static=static
    )


_OPTIONS = frozenset(
    name
    for name, p in inspect.signature(ransac_umeyama).parameters.items()
    if p.kind is p.KEYWORD_ONLY
)
"""The keyword options of `ransac_umeyama` (those `batched_ransac_umeyama` passes on)."""


def _batch_keys(key, batch: int):
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    typed = jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
    single = key.ndim == 0 if typed else key.ndim == 1
    if single:
        return jax.random.split(key, batch)
    if key.shape[0] != batch:
        raise ValueError(f"keys: expected {batch} keys (one per sample), got {key.shape[0]}")
    return key


def batched_ransac_umeyama(keys, source, target, valid, *, vectorize=None, **options) -> RansacFit:
    """`ransac_umeyama` over a batch: source, target (B, N, 3), valid (B, N).

    keys: one key (split into B) or B keys; sample b uses key b, so results equal per-sample
    `ransac_umeyama(keys[b], ...)` calls. `scale_reference` may be a scalar or (B,).
    vectorize: True = `vmap` over the batch, False = a sequential `lax.map` (one sample's
      program at a time), None (default) = False on CPU, True on accelerators. On XLA CPU the
      batched program is slower per sample than the per-sample one (benchmarks/README.md,
      "RANSAC on CPU").
    Options as in `ransac_umeyama`; results have a leading B axis.
    """
    source, target, valid = jnp.asarray(source), jnp.asarray(target), jnp.asarray(valid)
    _check_inputs(source, target, valid, batched=True)
    keys = _batch_keys(keys, source.shape[0])
    unknown = sorted(set(options) - _OPTIONS)
    if unknown:
        raise ValueError(f"options: unknown keyword arguments {unknown}")
    scale_reference = options.pop("scale_reference", None)
    if vectorize is None:
        vectorize = jax.default_backend() != "cpu"
    fn = functools.partial(ransac_umeyama, **options)
    if scale_reference is None or jnp.ndim(scale_reference) == 0:
        per_sample = functools.partial(fn, scale_reference=scale_reference)
        args = (keys, source, target, valid)
    else:
        per_sample = lambda k, s, t, v, r: fn(k, s, t, v, scale_reference=r)
        args = (keys, source, target, valid, jnp.asarray(scale_reference))
    if vectorize:
        return jax.vmap(per_sample)(*args)
    return jax.lax.map(lambda a: per_sample(*a), args)


@functools.partial(jax.jit, static_argnames=("num_iterations",))
def _official_impl(key, source, target, valid, *, num_iterations):
    dtype = jnp.result_type(source, target, jnp.float32)
    source, target = source.astype(dtype), target.astype(dtype)
    valid = valid & jnp.all(jnp.isfinite(source), -1) & jnp.all(jnp.isfinite(target), -1)
    n_valid = jnp.sum(valid)
    count = jnp.maximum(n_valid, 1)
    norm_t = jnp.sum(jnp.where(valid, jnp.linalg.norm(target, axis=-1), 0.0)) / count
    norm_s = jnp.sum(jnp.where(valid, jnp.linalg.norm(source, axis=-1), 0.0)) / count
    tiny = jnp.finfo(dtype).tiny
    pass_t = jnp.maximum(norm_t / jnp.maximum(norm_s, tiny), norm_s / jnp.maximum(norm_t, tiny))
    stop_t = pass_t / 100.0
    mu_s, mu_t, src_c, tgt_c = _centred(source, target, valid)

    features, const = _features(src_c, tgt_c, valid)
    hyp = _hypotheses(key, features, valid, num_iterations, OFFICIAL_SAMPLE_SIZE, True, False, 0.0)
    # Official scoring: residual |t - R^T s - t_h| with the hypothesis' own translation
    # t_h = mean(t_drawn) - R mean(s_drawn); in centred coordinates the same residuals use the
    # translation t_h + R^T mu_s - mu_t.
    rot = hyp.pose[:, :3, :3]
    rot_t = jnp.swapaxes(rot, -1, -2)
    trans_orig = hyp.pose[:, :3, 3] + mu_t - rot @ mu_s  # hypothesis translation, original frames
    trans_c = trans_orig + rot_t @ mu_s - mu_t  # same residuals in the centred frames
    sq = _hypothesis_residuals(features, const, rot_t, trans_c, jnp.ones(num_iterations, dtype))
    sq = jnp.where(valid[None, :], sq, 0.0)
    score = jnp.sqrt(jnp.sum(sq, axis=-1))
    score = jnp.where(jnp.isfinite(score), score, jnp.inf)
    # Sequential loop semantics: best so far replaced on strict improvement, stop once < stop_t.
    running = jax.lax.cummin(score)
    stopped = running < stop_t
    last = jnp.where(jnp.any(stopped), jnp.argmax(stopped), num_iterations - 1)
    best = jnp.argmin(jnp.where(jnp.arange(num_iterations) <= last, score, jnp.inf))
    found = score[best] < _OFFICIAL_INITIAL_RESIDUAL
    inliers = (jnp.sqrt(sq[best]) < pass_t) & valid
    first_valid = jnp.argmax(valid)
    n_in = jnp.sum(inliers) - inliers[first_valid].astype(jnp.int32)  # count_nonzero(indices)
    ratio = jnp.where(found, n_in / count, 0.0)
    weights = jnp.where(found, inliers, valid).astype(dtype)
    final = umeyama(src_c, tgt_c, weights, rank_tol=0.0)
    ok = (n_valid >= OFFICIAL_MIN_POINTS) & (ratio >= OFFICIAL_MIN_INLIER_RATIO) & final.valid
    pose = _uncentre(final.pose[:3, :3], final.pose[:3, 3], mu_s, mu_t)
    fit = RansacFit(pose, jnp.ones((), dtype), ratio, inliers, ok)
    return _invalid(fit)


def official_estimate_rigid(
    key, source, target, valid, *, num_iterations: int = OFFICIAL_ITERATIONS
) -> RansacFit:
    """The official One2Any solver (docs/evaluation.md §8.6), reproduced in JAX for parity studies.

    Semantics kept on purpose: `num_iterations` hypotheses of 5 correspondences drawn WITH
    replacement from the valid points; each scored by the L2 norm of all residual vectors
    computed with the TRANSPOSED hypothesis rotation (`|t - R^T s - t_h|`); inlier threshold
    PassT = max of the mean-norm ratios target/source and source/target (a distance in
    metres, ~1 for ROC-derived clouds); the best score so far is replaced on strict
    improvement and the loop stops once it is below PassT / 100 (here: later hypotheses are
    masked out); the inlier count of the best hypothesis skips point index 0 (the first valid
    point); inlier ratio < 0.1 is a failure; fewer than 5 valid points is a failure; the final
    rigid Umeyama fit on the best hypothesis' inliers is correct (not transposed).

    Failures return the identity pose with valid False (the official code returns identity
    too, which the evaluator composes with T_ref). Jitted, fixed iteration count; the random
    draws differ from numpy's, the decision rules do not.

    Returns:
      RansacFit with `inlier_mask` / `inlier_ratio` of the best hypothesis under PassT (the
      official ratio, used for the failure rule) and scale 1.
    """
    source, target, valid = jnp.asarray(source), jnp.asarray(target), jnp.asarray(valid)
    _check_inputs(source, target, valid, batched=False)
    if not (isinstance(num_iterations, int) and num_iterations >= 1):
        raise ValueError(f"num_iterations: expected a positive int, got {num_iterations!r}")
    return _official_impl(key, source, target, valid, num_iterations=num_iterations)
