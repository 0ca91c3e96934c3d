"""Weighted Umeyama fit against an independent float64 reference (Horn's quaternion method)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from o2a_jax.geometry.pose import random_rotation
from o2a_jax.geometry.umeyama import umeyama

PAD = 64


def _horn_reference(source, target, weights, with_scale):
    """Float64 weighted absolute orientation via Horn's unit quaternion (always a rotation)."""
    w = weights / weights.sum()
    mu_s, mu_t = w @ source, w @ target
    a, b = source - mu_s, target - mu_t
    m = (w[:, None] * a).T @ b  # sum w a b^T
    sxx, sxy, sxz = m[0]
    syx, syy, syz = m[1]
    szx, szy, szz = m[2]
    n = np.array(
        [
            [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
            [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
            [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
            [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
        ]
    )
    q = np.linalg.eigh(n)[1][:, -1]
    w0, x, y, z = q
    rot = np.array(
        [
            [w0**2 + x**2 - y**2 - z**2, 2 * (x * y - w0 * z), 2 * (x * z + w0 * y)],
            [2 * (x * y + w0 * z), w0**2 - x**2 + y**2 - z**2, 2 * (y * z - w0 * x)],
            [2 * (x * z - w0 * y), 2 * (y * z + w0 * x), w0**2 - x**2 - y**2 + z**2],
        ]
    )
    scale = np.sum(w[:, None] * b * (a @ rot.T)) / np.sum(w[:, None] * a * a) if with_scale else 1
    pose = np.eye(4)
    pose[:3, :3] = scale * rot
    pose[:3, 3] = mu_t - scale * rot @ mu_s
    return pose, scale


@functools.partial(jax.jit, static_argnames="with_scale")
def _fit(source, target, weights, with_scale=False):
    return umeyama(source, target, weights, with_scale=with_scale)


def _padded(rng, n, source, target, weights):
    """Pad to PAD points with garbage coordinates (NaN, huge) and zero weight."""
    garbage = rng.choice([np.nan, 1e30, -7.0], size=(PAD - n, 3))
    return (
        np.concatenate([source, garbage]).astype(np.float32),
        np.concatenate([target, garbage[::-1]]).astype(np.float32),
        np.concatenate([weights, np.zeros(PAD - n)]).astype(np.float32),
    )


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(6, PAD),
    with_scale=st.booleans(),
    noise=st.sampled_from([0.0, 0.01]),
    weighted=st.booleans(),
)
def test_recovers_rigid_and_similarity_transforms_like_float64_reference(
    seed, n, with_scale, noise, weighted
):
    rng = np.random.default_rng(seed)
    source = rng.normal(size=(n, 3)) * [0.08, 0.05, 0.03] + [0.0, 0.0, 0.7]
    scale = rng.uniform(0.5, 2.0) if with_scale else 1.0
    rot = random_rotation(rng)
    trans = rng.uniform(-0.5, 0.5, size=3)
    target = scale * source @ rot.T + trans + noise * rng.normal(size=(n, 3)) * 0.01
    weights = rng.uniform(0.1, 2.0, size=n) if weighted else np.ones(n)
    src32, tgt32, w32 = _padded(rng, n, source, target, weights)
    # the reference sees exactly the float32-rounded inputs the fit sees
    ref_pose, ref_scale = _horn_reference(
        src32[:n].astype(np.float64),
        tgt32[:n].astype(np.float64),
        w32[:n].astype(np.float64),
        with_scale,
    )
    fit = _fit(src32, tgt32, w32, with_scale=with_scale)
    assert bool(fit.valid)
    np.testing.assert_allclose(np.asarray(fit.pose), ref_pose, atol=1e-5)
    np.testing.assert_allclose(float(fit.scale), ref_scale, rtol=1e-5)
    if noise == 0.0:
        np.testing.assert_allclose(np.asarray(fit.pose)[:3, :3], scale * rot, atol=1e-5)
        np.testing.assert_allclose(np.asarray(fit.pose)[:3, 3], trans, atol=1e-5)


def test_reflected_target_gives_a_proper_rotation():
    rng = np.random.default_rng(0)
    source = rng.normal(size=(30, 3))
    target = source * [1.0, 1.0, -1.0]  # a mirror image: no rotation fits exactly
    fit = _fit(source.astype(np.float32), target.astype(np.float32), np.ones(30, np.float32))
    rot = np.asarray(fit.pose)[:3, :3]
    assert bool(fit.valid)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-5)
    ref_pose, _ = _horn_reference(source, target, np.ones(30), False)
    np.testing.assert_allclose(np.asarray(fit.pose), ref_pose, atol=1e-5)


@pytest.mark.parametrize("n_real", [0, 1, 2])
def test_too_few_points_are_invalid_and_finite(n_real):
    rng = np.random.default_rng(1)
    source = rng.normal(size=(8, 3)).astype(np.float32)
    weights = np.zeros(8, np.float32)
    weights[:n_real] = 1.0
    fit = _fit(source, source + 1.0, weights)
    assert not bool(fit.valid)
    np.testing.assert_array_equal(np.asarray(fit.pose), np.eye(4))
    assert float(fit.scale) == 1.0


def test_collinear_and_coincident_points_are_invalid_but_planar_points_are_valid():
    t = np.linspace(-1, 1, 10)[:, None]
    line = (np.array([0.1, 0.2, 0.7]) + t * np.array([0.3, -0.1, 0.2])).astype(np.float32)
    ones = np.ones(10, np.float32)
    for cloud in (line, np.broadcast_to(line[:1], line.shape)):
        fit = _fit(cloud, cloud + 0.5, ones, with_scale=True)
        assert not bool(fit.valid)
        assert np.isfinite(np.asarray(fit.pose)).all() and np.isfinite(float(fit.scale))
    plane = np.random.default_rng(2).normal(size=(10, 3)).astype(np.float32) * [1, 1, 0]
    rot = random_rotation(np.random.default_rng(3))
    fit = _fit(plane, (plane @ rot.T).astype(np.float32), ones)
    assert bool(fit.valid)
    np.testing.assert_allclose(np.asarray(fit.pose)[:3, :3], rot, atol=1e-5)


def test_vmap_matches_individual_fits_and_weights_none_means_uniform():
    rng = np.random.default_rng(4)
    source = rng.normal(size=(5, 20, 3)).astype(np.float32)
    rots = np.stack([random_rotation(rng) for _ in range(5)])
    target = np.einsum("bij,bnj->bni", rots, source).astype(np.float32)
    weights = (rng.uniform(size=(5, 20)) < 0.7).astype(np.float32)
    batched = jax.jit(jax.vmap(umeyama))(source, target, weights)
    broadcast = _fit(source, target, weights)  # leading dims work without vmap as well
    for b in range(5):
        single = _fit(source[b], target[b], weights[b])
        np.testing.assert_allclose(np.asarray(batched.pose[b]), np.asarray(single.pose), atol=1e-6)
        np.testing.assert_allclose(
            np.asarray(broadcast.pose[b]), np.asarray(single.pose), atol=1e-6
        )
    uniform = jax.jit(umeyama)(source[0], target[0])
    np.testing.assert_allclose(
        np.asarray(uniform.pose),
        np.asarray(_fit(source[0], target[0], np.ones(20, np.float32)).pose),
    )


def test_bad_shapes_raise_naming_the_argument():
    pts = np.zeros((4, 3), np.float32)
    with pytest.raises(ValueError, match="^source:"):
        umeyama(np.zeros((4, 2)), np.zeros((4, 2)), np.ones(4))
    with pytest.raises(ValueError, match="^target:"):
        umeyama(pts, np.zeros((5, 3)), np.ones(4))
    with pytest.raises(ValueError, match="^weights:"):
        umeyama(pts, pts, np.ones(5))


def test_degenerate_fit_has_finite_gradients():
    source = jnp.ones((6, 3))
    grad = jax.jit(jax.grad(lambda s: jnp.sum(umeyama(s, s + 1.0, jnp.zeros(6)).pose)))(source)
    assert np.isfinite(np.asarray(grad)).all()
