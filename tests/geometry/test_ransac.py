"""RANSAC-Umeyama: robustness to gross outliers, masking, batching, official-solver parity."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from o2a_jax.geometry import ransac
from o2a_jax.geometry.pose import rotation_error_deg, rotation_matrix
from o2a_jax.geometry.umeyama import umeyama

N = 600
CENTRE = np.array([0.0, 0.0, 0.8])  # object 0.8 m in front of the reference camera


def _box_cloud(rng, n=N):
    return rng.uniform(-1, 1, (n, 3)) * [0.05, 0.04, 0.03] + CENTRE


def _orbit(axis, degrees):
    """Relative camera pose rotating the scene by `degrees` about `axis` through the object."""
    rot = rotation_matrix(np.asarray(axis, float), np.radians(degrees))
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = CENTRE - rot @ CENTRE
    return pose


def _apply(pose, points):
    return points @ pose[:3, :3].T + pose[:3, 3]


def _errors(fit_pose, true_pose):
    fit_pose = np.asarray(fit_pose, np.float64)
    rot = float(rotation_error_deg(fit_pose, true_pose))
    return rot, float(np.linalg.norm(fit_pose[:3, 3] - true_pose[:3, 3]))


def _f32(*arrays):
    return tuple(np.asarray(a, np.float32) for a in arrays)


def test_recovers_pose_with_30_percent_gross_outliers_where_umeyama_fails():
    rng = np.random.default_rng(0)
    source = _box_cloud(rng) - CENTRE  # object frame, as in the torch baseline benchmark
    true = np.eye(4)
    true[:3, :3] = rotation_matrix(np.array([0.3, 1.0, -0.2]), np.radians(40.0))
    true[:3, 3] = [0.03, -0.02, 0.7]
    target = _apply(true, source) + 0.001 * rng.normal(size=source.shape)
    outliers = rng.permutation(N)[: int(0.3 * N)]
    wrong = true.copy()
    wrong[:3, :3] = true[:3, :3] @ rotation_matrix(np.array([1.0, 0.0, 0.0]), np.pi * 0.8)
    target[outliers] = _apply(wrong, source[outliers])  # structured outliers: a wrong pose
    source, target = _f32(source, target)
    valid = np.ones(N, bool)
    plain = umeyama(source, target)
    assert _errors(plain.pose, true)[0] > 10.0
    fit = ransac.ransac_umeyama(jax.random.key(0), source, target, valid)
    rot_err, trans_err = _errors(fit.pose, true)
    assert bool(fit.valid) and rot_err < 1.0 and trans_err < 0.002
    assert 0.65 < float(fit.inlier_ratio) < 0.75
    inlier = np.asarray(fit.inlier_mask)
    assert not inlier[outliers].any() and inlier.sum() > 0.65 * N


def test_official_solver_fails_spuriously_at_large_rotations_while_default_succeeds():
    rng = np.random.default_rng(1)
    source = _box_cloud(rng)
    valid = np.ones(N, bool)
    for degrees, official_ok in ((20.0, True), (60.0, False), (90.0, False), (120.0, False)):
        true = _orbit([0.0, 1.0, 0.0], degrees)  # orbit about the vertical axis
        target = _apply(true, source) + 0.003 * rng.normal(size=source.shape)
        src, tgt = _f32(source, target)
        official = ransac.official_estimate_rigid(jax.random.key(2), src, tgt, valid)
        assert bool(official.valid) == official_ok, degrees
        if official_ok:
            assert _errors(official.pose, true)[0] < 1.0
        else:  # transposed-rotation residuals |(R - R^T) x| > PassT ~ 1 m for every point
            np.testing.assert_array_equal(np.asarray(official.pose), np.eye(4))
            assert float(official.inlier_ratio) < 0.1
        fit = ransac.ransac_umeyama(jax.random.key(2), src, tgt, valid)
        assert bool(fit.valid) and _errors(fit.pose, true)[0] < 1.0, degrees


def test_official_solver_uses_all_points_and_its_failure_rules():
    rng = np.random.default_rng(3)
    source = _box_cloud(rng)
    true = _orbit([0.0, 0.0, 1.0], 30.0)  # about the viewing axis: (R - R^T) x stays small
    target = _apply(true, source)
    src, tgt = _f32(source, target)
    valid = np.ones(N, bool)
    official = ransac.official_estimate_rigid(jax.random.key(0), src, tgt, valid)
    assert bool(official.valid)
    # PassT ~ 1 m: everything is an inlier, but the count skips index 0
    assert float(official.inlier_ratio) == pytest.approx((N - 1) / N)
    np.testing.assert_allclose(np.asarray(official.pose), true, atol=1e-4)
    few = np.zeros(N, bool)
    few[:4] = True
    failed = ransac.official_estimate_rigid(jax.random.key(0), src, tgt, few)
    assert not bool(failed.valid)
    np.testing.assert_array_equal(np.asarray(failed.pose), np.eye(4))


@pytest.mark.parametrize("n_valid", [0, 2])
def test_empty_or_tiny_masks_give_invalid_finite_results(n_valid):
    rng = np.random.default_rng(4)
    src, tgt = _f32(_box_cloud(rng), _box_cloud(rng))
    valid = np.zeros(N, bool)
    valid[:n_valid] = True
    for fit in (
        ransac.ransac_umeyama(jax.random.key(0), src, tgt, valid),
        ransac.official_estimate_rigid(jax.random.key(0), src, tgt, valid),
    ):
        assert not bool(fit.valid)
        np.testing.assert_array_equal(np.asarray(fit.pose), np.eye(4))
        assert float(fit.inlier_ratio) == 0.0 and not np.asarray(fit.inlier_mask).any()


def test_padding_with_garbage_gives_the_same_fit_as_the_compact_cloud():
    rng = np.random.default_rng(5)
    n = 400
    source = _box_cloud(rng, n)
    true = _orbit([1.0, 1.0, 0.0], 70.0)
    target = _apply(true, source) + 0.002 * rng.normal(size=source.shape)
    target[:100] += rng.uniform(-0.1, 0.1, (100, 3))
    compact_src, compact_tgt = np.zeros((N, 3)), np.zeros((N, 3))  # valid points first
    compact_src[:n], compact_tgt[:n] = source, target
    compact_valid = np.arange(N) < n
    pad_src, pad_tgt = np.full((N, 3), np.nan), np.full((N, 3), 1e30)  # garbage in between
    slots = np.sort(rng.permutation(N)[:n])
    pad_src[slots], pad_tgt[slots] = source, target
    valid = np.zeros(N, bool)
    valid[slots] = True
    key = jax.random.key(7)
    compact = ransac.ransac_umeyama(key, *_f32(compact_src, compact_tgt), compact_valid)
    padded = ransac.ransac_umeyama(key, *_f32(pad_src, pad_tgt), valid)
    assert bool(padded.valid) and _errors(padded.pose, true)[0] < 1.0
    np.testing.assert_allclose(np.asarray(padded.pose), np.asarray(compact.pose), atol=1e-5)
    np.testing.assert_array_equal(
        np.asarray(padded.inlier_mask)[slots], np.asarray(compact.inlier_mask)[:n]
    )
    assert not np.asarray(padded.inlier_mask)[~valid].any()
    assert float(padded.inlier_ratio) == pytest.approx(float(compact.inlier_ratio))


def test_hypothesis_samples_are_distinct_valid_points_drawn_uniformly():
    valid = jnp.asarray(np.arange(50) % 5 != 0)  # 40 valid points
    draw = jax.jit(lambda key, v: ransac.sample_hypothesis_indices(key, v, 4000, 5))
    idx = np.asarray(draw(jax.random.key(0), valid))
    assert idx.shape == (4000, 5) and np.asarray(valid)[idx].all()
    assert all(len(set(row)) == 5 for row in idx)
    counts = np.bincount(idx.ravel(), minlength=50)[np.asarray(valid)]
    expected = 4000 * 5 / 40
    assert np.abs(counts - expected).max() < 5 * np.sqrt(expected)  # ~5 sigma


def test_absolute_threshold_inliers_and_similarity_fit():
    rng = np.random.default_rng(6)
    source = _box_cloud(rng)
    true = _orbit([0.0, 1.0, 1.0], 50.0)
    true[:3, :3] *= 1.5
    target = _apply(true, source) + 0.001 * rng.normal(size=source.shape)
    target[:60] += 0.05
    src, tgt = _f32(source, target)
    fit = ransac.ransac_umeyama(
        jax.random.key(1),
        src,
        tgt,
        np.ones(N, bool),
        inlier_threshold=0.005,
        threshold_mode="absolute",
        with_scale=True,
    )
    pose = np.asarray(fit.pose, np.float64)
    assert float(fit.scale) == pytest.approx(1.5, rel=5e-3)
    np.testing.assert_allclose(pose, true, atol=5e-3)
    residual = np.linalg.norm(target - _apply(pose, source), axis=-1)
    np.testing.assert_array_equal(np.asarray(fit.inlier_mask), residual < 0.005)


def test_batched_matches_per_sample_calls_and_works_under_jit():
    rng = np.random.default_rng(7)
    sources = np.stack([_box_cloud(rng) for _ in range(3)])
    poses = [_orbit(rng.normal(size=3), d) for d in (30.0, 90.0, 160.0)]
    targets = np.stack([_apply(p, s) for p, s in zip(poses, sources, strict=True)])
    valid = np.ones((3, N), bool)
    keys = jax.random.split(jax.random.key(3), 3)
    src, tgt = _f32(sources, targets)
    batched = jax.jit(ransac.batched_ransac_umeyama)(keys, src, tgt, valid)
    assert batched.pose.shape == (3, 4, 4) and bool(np.all(batched.valid))
    for b in range(3):
        single = ransac.ransac_umeyama(keys[b], src[b], tgt[b], valid[b])
        np.testing.assert_allclose(np.asarray(batched.pose[b]), np.asarray(single.pose), atol=1e-6)
        np.testing.assert_allclose(np.asarray(batched.pose[b]), poses[b], atol=1e-5)
    vectorized = ransac.batched_ransac_umeyama(keys, src, tgt, valid, vectorize=True)
    np.testing.assert_allclose(np.asarray(vectorized.pose), np.asarray(batched.pose), atol=1e-6)
    one_key = jax.jit(ransac.batched_ransac_umeyama)(jax.random.key(3), src, tgt, valid)
    np.testing.assert_array_equal(np.asarray(one_key.pose), np.asarray(batched.pose))  # split


def test_bad_arguments_raise_naming_them():
    pts = np.zeros((10, 3), np.float32)
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="^valid:"):
        ransac.ransac_umeyama(key, pts, pts, np.ones(10, np.int32))
    with pytest.raises(ValueError, match="^target:"):
        ransac.ransac_umeyama(key, pts, pts[:5], np.ones(10, bool))
    with pytest.raises(ValueError, match="^threshold_mode:"):
        ransac.ransac_umeyama(key, pts, pts, np.ones(10, bool), threshold_mode="metres")
    with pytest.raises(ValueError, match="^sample_size:"):
        ransac.ransac_umeyama(key, pts, pts, np.ones(10, bool), sample_size=2)
    with pytest.raises(ValueError, match="^keys:"):
        ransac.batched_ransac_umeyama(
            jax.random.split(key, 3), pts[None], pts[None], np.ones((1, 10), bool)
        )
    with pytest.raises(ValueError, match="^options:"):
        ransac.batched_ransac_umeyama(key, pts[None], pts[None], np.ones((1, 10), bool), foo=1)
