"""Weighted least-squares rigid / similarity fit (Umeyama 1991) in JAX, jit- and vmap-able.

Finds `target ~ s R source + t` minimising `sum_n w_n ||target_n - (s R source_n + t)||^2` over
static-shape (padded) point sets: a padded point has weight 0 and its coordinates are ignored,
even if they are NaN or inf.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

RANK_TOL = 1e-5
"""Collinearity tolerance: a fit is valid only if the second singular value of the weighted
cross-covariance exceeds RANK_TOL times the largest. For noise-free data the singular values are
the source's principal variances, so this rejects point sets thinner than ~1:300 (std ratio);
float32 rounding of exactly collinear points gives ratios ~1e-7, well below it."""


class UmeyamaFit(NamedTuple):
    """Result of `umeyama` (leading batch dimensions as the inputs').

    pose: (..., 4, 4) float32, `[s R | t]`, maps source to target coordinates (identity when
      invalid).
    scale: (...) float32 s (1 for rigid fits and when invalid).
    valid: (...) bool: at least 3 positive-weight points that are not collinear.
    """

    pose: jax.Array
    scale: jax.Array
    valid: jax.Array


def _check_inputs(source, target, weights) -> None:
    if source.ndim < 2 or source.shape[-1] != 3:
        raise ValueError(f"source: expected shape (..., N, 3), got {tuple(source.shape)}")
    if tuple(target.shape) != tuple(source.shape):
        raise ValueError(
            f"target: shape {tuple(target.shape)} does not match source {tuple(source.shape)}"
        )
    if tuple(weights.shape) != tuple(source.shape[:-1]):
        raise ValueError(
            f"weights: expected shape {tuple(source.shape[:-1])}, got {tuple(weights.shape)}"
        )


def weighted_moments(source, target, weights):
    """Weighted means and cross-covariance of corresponding points.

    Args:
      source, target: (..., N, 3); weights: (..., N) >= 0 (points with weight <= 0 ignored).
    Returns:
      (mu_source (..., 3), mu_target (..., 3), cov (..., 3, 3) = sum w (t - mu_t)(s - mu_s)^T / W,
      var_source (...) = sum w ||s - mu_s||^2 / W, count (...) of positive-weight points).
    """
    positive = weights > 0
    w = jnp.where(positive, weights, 0.0)
    source = jnp.where(positive[..., None], source, 0.0)
    target = jnp.where(positive[..., None], target, 0.0)
    total = jnp.sum(w, axis=-1)
    w = w / jnp.maximum(total, jnp.finfo(w.dtype).tiny)[..., None]
    mu_s = jnp.einsum("...n,...nj->...j", w, source)
    mu_t = jnp.einsum("...n,...nj->...j", w, target)
    src_c = source - mu_s[..., None, :]
    tgt_c = target - mu_t[..., None, :]
    cov = jnp.einsum("...n,...ni,...nj->...ij", w, tgt_c, src_c)
    var_s = jnp.einsum("...n,...nj,...nj->...", w, src_c, src_c)
    return mu_s, mu_t, cov, var_s, jnp.sum(positive, axis=-1)


def _det3(m):
    """Determinant of (..., 3, 3) matrices by cofactors (cheaper than LU for 3x3)."""
    return (
        m[..., 0, 0] * (m[..., 1, 1] * m[..., 2, 2] - m[..., 1, 2] * m[..., 2, 1])
        - m[..., 0, 1] * (m[..., 1, 0] * m[..., 2, 2] - m[..., 1, 2] * m[..., 2, 0])
        + m[..., 0, 2] * (m[..., 1, 0] * m[..., 2, 1] - m[..., 1, 1] * m[..., 2, 0])
    )


def fit_from_moments(
    mu_s, mu_t, cov, var_s, count, *, with_scale: bool, rank_tol: float = RANK_TOL
) -> UmeyamaFit:
    """Umeyama's closed form from the moments of `weighted_moments` (batched over leading dims)."""
    valid_count = count >= 3
    # Replace degenerate covariances before the SVD so neither values nor gradients go NaN.
    fallback = jnp.diag(jnp.array([3.0, 2.0, 1.0], cov.dtype))
    u, d, vt = jnp.linalg.svd(jnp.where(valid_count[..., None, None], cov, fallback))
    spread = d[..., 0] > jnp.finfo(cov.dtype).tiny
    valid = valid_count & spread & (d[..., 1] > rank_tol * d[..., 0])
    sign = jnp.sign(_det3(u) * _det3(vt))
    sign = jnp.where(sign == 0, 1.0, sign)
    flip = jnp.stack([jnp.ones_like(sign), jnp.ones_like(sign), sign], axis=-1)
    rot = jnp.einsum("...ij,...j,...jk->...ik", u, flip, vt)
    if with_scale:
        scale = jnp.sum(d * flip, axis=-1) / jnp.maximum(var_s, jnp.finfo(cov.dtype).tiny)
        scale = jnp.where(valid, scale, 1.0)
    else:
        scale = jnp.ones_like(d[..., 0])
    eye = jnp.broadcast_to(jnp.eye(3, dtype=cov.dtype), rot.shape)
    linear = jnp.where(valid[..., None, None], scale[..., None, None] * rot, eye)
    trans = jnp.where(valid[..., None], mu_t - jnp.einsum("...ij,...j->...i", linear, mu_s), 0.0)
    top = jnp.concatenate([linear, trans[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], cov.dtype), top.shape[:-2] + (1, 4))
    return UmeyamaFit(jnp.concatenate([top, bottom], axis=-2), scale, valid)


def umeyama(
    source, target, weights=None, *, with_scale: bool = False, rank_tol: float = RANK_TOL
) -> UmeyamaFit:
    """Weighted Umeyama fit `target ~ s R source + t`, reflection-corrected (det R = +1).

    Args:
      source, target: (..., N, 3) corresponding points (e.g. metres), any frames.
      weights: (..., N) >= 0, or None for all ones; weight 0 marks padding.
      with_scale: also fit the scale s (similarity); otherwise s = 1 (rigid).
      rank_tol: collinearity tolerance (see RANK_TOL).
    Returns:
      UmeyamaFit(pose (..., 4, 4), scale (...), valid (...)); with fewer than 3 positive-weight
      points, all-zero weights, or (near-)collinear points, valid is False and pose the identity.
      Never NaN for finite weights.

    R = U diag(1, 1, sign(det U det V)) V^T from the SVD U D V^T of the weighted cross-covariance
    sum w (t - mu_t)(s - mu_s)^T / W; s = tr(D diag(1, 1, +-1)) / var_s; t = mu_t - s R mu_s.
    """
    source, target = jnp.asarray(source), jnp.asarray(target)
    dtype = jnp.result_type(source, target, jnp.float32)
    source, target = source.astype(dtype), target.astype(dtype)
    weights = jnp.ones(source.shape[:-1], dtype) if weights is None else jnp.asarray(weights, dtype)
    _check_inputs(source, target, weights)
    moments = weighted_moments(source, target, weights)
    return fit_from_moments(*moments, with_scale=with_scale, rank_tol=rank_tol)
