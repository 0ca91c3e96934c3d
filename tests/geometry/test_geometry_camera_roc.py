"""Camera (intrinsics, depth, back-projection, crops) and ROC behaviour, numpy vs jax."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from o2a_jax.geometry import camera, roc
from o2a_jax.geometry.pose import rotation_matrix

K_FULL = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])


def _depth_map(rng, height=12, width=16):
    depth = rng.uniform(0.6, 0.9, size=(height, width)).astype(np.float32)
    depth[0, :3] = 0.0
    return depth


def _random_rigid(rng, max_angle=np.pi):
    axis = rng.normal(size=3)
    pose = np.eye(4)
    pose[:3, :3] = rotation_matrix(axis, rng.uniform(0.1, max_angle))
    pose[:3, 3] = rng.uniform(-0.2, 0.2, size=3)
    return pose


# --- validation -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad",
    [
        np.eye(4),
        np.zeros((3, 3)),
        np.array([[500.0, 0, 320], [0, 0.0, 240], [0, 0, 1]]),
        np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 2]]),
        np.array([[500.0, 0, np.nan], [0, 500, 240], [0, 0, 1]]),
        np.array([[500.0, 0, 320], [1e-3, 500, 240], [0, 0, 1]]),
        np.ones((3, 3), dtype=bool),
    ],
)
def test_bad_intrinsics_raise_naming_the_argument(bad):
    with pytest.raises(ValueError, match="^ref_K:"):
        camera.validate_intrinsics(bad, name="ref_K")


@pytest.mark.parametrize(
    "bad, what",
    [
        (np.array([[0.5, np.nan]], np.float32), "NaN"),
        (np.array([[0.5, -0.1]], np.float32), "negative"),
        (np.array([[500, 600]], np.uint16), "dtype"),
        (np.array([[True, False]]), "dtype"),
        (np.ones((2, 2, 1), np.float32), "shape"),
    ],
)
def test_bad_depth_raises_naming_the_argument(bad, what):
    with pytest.raises(ValueError, match=f"^query_depth:.*{what}"):
        camera.validate_depth(bad, name="query_depth")


def test_infinite_depth_is_missing_by_default_and_an_error_on_request():
    depth = np.array([[0.5, np.inf, -np.inf]], np.float32)
    np.testing.assert_array_equal(camera.validate_depth(depth), [[0.5, 0.0, 0.0]])
    with pytest.raises(ValueError, match="^depth:.*infinite"):
        camera.validate_depth(depth, allow_inf_as_missing=False)


def test_backproject_rejects_mask_shape_mismatch_and_bad_inputs():
    depth = np.ones((4, 5), np.float32)
    with pytest.raises(ValueError, match=r"mask.*\(4, 6\).*\(4, 5\)"):
        camera.backproject_depth(depth, K_FULL, np.ones((4, 6), bool))
    with pytest.raises(ValueError, match="^mask:.*bool"):
        camera.backproject_depth(depth, K_FULL, np.ones((4, 5), np.uint8))
    with pytest.raises(ValueError, match="^depth:.*NaN"):
        camera.backproject_depth(np.full((4, 5), np.nan, np.float32), K_FULL)
    with pytest.raises(ValueError, match="^K:"):
        camera.backproject_depth(depth, np.zeros((3, 3)))


# --- back-projection and projection --------------------------------------------------------


def test_backprojection_matches_per_pixel_pinhole_formula():
    rng = np.random.default_rng(0)
    depth = _depth_map(rng)
    depth[5, 5] = 0.0005  # below the 1 mm BOP rule
    mask = rng.uniform(size=depth.shape) < 0.8
    points, valid = camera.backproject_depth(depth, K_FULL, mask)
    assert points.dtype == np.float32 and points.shape == depth.shape + (3,)
    fx, fy, cx, cy = K_FULL[0, 0], K_FULL[1, 1], K_FULL[0, 2], K_FULL[1, 2]
    for v in range(depth.shape[0]):
        for u in range(depth.shape[1]):
            z = float(depth[v, u])
            ok = bool(mask[v, u]) and z >= 0.001
            assert valid[v, u] == ok
            want = [(u - cx) * z / fx, (v - cy) * z / fy, z] if ok else [0.0, 0.0, 0.0]
            np.testing.assert_allclose(points[v, u], want, rtol=1e-6, atol=1e-7)


def test_backprojection_numpy_and_jit_jax_agree_and_jax_treats_bad_depth_as_invalid():
    rng = np.random.default_rng(1)
    depth = _depth_map(rng)
    points_np, valid_np = camera.backproject_depth(depth, K_FULL)
    fn = jax.jit(lambda d, k: camera.backproject_depth(d, k))
    points_j, valid_j = fn(jnp.asarray(depth), jnp.asarray(K_FULL, jnp.float32))
    assert isinstance(points_j, jax.Array)
    np.testing.assert_allclose(np.asarray(points_j), points_np, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(valid_j), valid_np)
    bad = depth.copy()
    bad[1, 1], bad[2, 2], bad[3, 3] = np.nan, -1.0, np.inf
    points_b, valid_b = fn(jnp.asarray(bad), jnp.asarray(K_FULL, jnp.float32))
    assert not np.asarray(valid_b)[[1, 2, 3], [1, 2, 3]].any()
    assert np.isfinite(np.asarray(points_b)).all()


def test_projection_inverts_backprojection():
    rng = np.random.default_rng(2)
    depth = _depth_map(rng)
    points, valid = camera.backproject_depth(depth, K_FULL)
    uv = camera.project_points(points[valid].astype(np.float64), K_FULL)
    v, u = np.nonzero(valid)
    np.testing.assert_allclose(uv, np.stack([u, v], axis=-1), atol=5e-5)  # float32 points


@pytest.mark.parametrize(
    "x0, y0, crop_w, crop_h, out",
    [(100, 50, 288, 288, 192), (-20, 30, 150, 210, 64), (7, 9, 32, 32, 16), (0, 0, 40, 40, 40)],
)
def test_crop_intrinsics_agree_with_nearest_neighbour_resampling(x0, y0, crop_w, crop_h, out):
    K_crop = camera.crop_intrinsics(K_FULL, x0, y0, crop_w, crop_h, out)
    sx, sy = crop_w / out, crop_h / out
    j = np.arange(out)
    src_u = x0 + np.floor(j * sx)  # the source column INTER_NEAREST samples
    src_v = y0 + np.floor(j * sy)
    uu, vv = np.meshgrid(src_u, src_v)
    z = np.full(uu.shape, 0.7)
    rays = np.linalg.inv(K_FULL) @ np.stack([uu, vv, np.ones_like(uu)]).reshape(3, -1)
    sampled = (rays * z.reshape(-1)).T.reshape(out, out, 3)  # 3D point of each sampled pixel
    dest = camera.project_points(sampled, K_crop)  # where K_crop places it, (u, v)
    jj, ii = np.meshgrid(j, j)
    # floor sampling: the sampled pixel sits in (j - 1/s, j] destination pixels
    assert np.all(dest[..., 0] <= jj + 1e-9) and np.all(dest[..., 0] > jj - 1.0 / sx - 1e-9)
    assert np.all(dest[..., 1] <= ii + 1e-9) and np.all(dest[..., 1] > ii - 1.0 / sy - 1e-9)
    if float(sx).is_integer() and float(sy).is_integer():
        np.testing.assert_allclose(dest[..., 0], jj, atol=1e-9)
        np.testing.assert_allclose(dest[..., 1], ii, atol=1e-9)


def test_crop_intrinsics_rejects_bad_sizes():
    with pytest.raises(ValueError, match="^crop_w:"):
        camera.crop_intrinsics(K_FULL, 0, 0, 0, 10, 192)


# --- ROC ---------------------------------------------------------------------------------


def _reference_cloud(rng, n=200):
    return rng.uniform([-0.05, -0.03, 0.7], [0.06, 0.04, 0.78], size=(n, 3))


def test_roc_scale_matrix_matches_definition_and_round_trips():
    rng = np.random.default_rng(3)
    cloud = _reference_cloud(rng)
    valid = rng.uniform(size=len(cloud)) < 0.9
    cloud_with_junk = np.where(valid[:, None], cloud, 99.0)  # invalid points must be ignored
    S = roc.roc_scale_matrix(cloud_with_junk, valid)
    pts = cloud[valid]
    centre = (pts.max(0) + pts.min(0)) / 2
    s = 1.0 / (1.1 * (pts.max(0) - pts.min(0)).max())
    want = np.eye(4)
    want[:3, :3] *= s
    want[:3, 3] = -s * centre
    np.testing.assert_allclose(S, want, rtol=1e-12)
    Y = roc.points_to_roc(pts, S)
    assert Y.min() >= 0.045 - 1e-9 and Y.max() <= 0.955 + 1e-9
    assert np.isclose(Y.min(), 0.5 - 0.5 / 1.1) or np.isclose(Y.max(), 0.5 + 0.5 / 1.1)
    np.testing.assert_allclose(roc.roc_to_points(Y, S), pts, atol=1e-6)


def test_roc_scale_matrix_accepts_point_maps_and_rejects_degenerate_clouds():
    rng = np.random.default_rng(4)
    cloud = _reference_cloud(rng, 48).astype(np.float32)
    valid = np.ones(48, bool)
    S_map = roc.roc_scale_matrix(cloud.reshape(6, 8, 3), valid.reshape(6, 8))
    np.testing.assert_allclose(S_map, roc.roc_scale_matrix(cloud, valid))
    assert S_map.dtype == np.float32
    with pytest.raises(ValueError, match="^valid:.*no valid"):
        roc.roc_scale_matrix(cloud, np.zeros(48, bool))
    one = np.zeros(48, bool)
    one[3] = True
    with pytest.raises(ValueError, match="^points:.*zero extent"):
        roc.roc_scale_matrix(cloud, one)
    with pytest.raises(ValueError, match="^valid:.*shape"):
        roc.roc_scale_matrix(cloud, valid[:10])


def test_roc_scale_matrix_under_jit_is_finite_for_empty_clouds():
    cloud = jnp.ones((5, 3))
    S = jax.jit(roc.roc_scale_matrix)(cloud, jnp.zeros(5, bool))
    assert np.isfinite(np.asarray(S)).all()


def test_query_gt_roc_equals_independent_computation():
    rng = np.random.default_rng(5)
    ref_cloud = _reference_cloud(rng)
    S = roc.roc_scale_matrix(ref_cloud, np.ones(len(ref_cloud), bool))
    T_rel = _random_rigid(rng)
    query_points = ref_cloud @ T_rel[:3, :3].T + T_rel[:3, 3]  # same surface seen by the query
    got = roc.query_gt_roc(query_points.reshape(10, 20, 3), T_rel, S).reshape(-1, 3)
    back = np.linalg.solve(T_rel, np.c_[query_points, np.ones(len(query_points))].T).T
    want = (S @ back.T).T[:, :3] + 0.5
    np.testing.assert_allclose(got, want, atol=1e-12)
    np.testing.assert_allclose(got, roc.points_to_roc(ref_cloud, S), atol=1e-12)


def test_roc_functions_give_the_same_numbers_on_numpy_and_jax():
    rng = np.random.default_rng(6)
    cloud = _reference_cloud(rng).astype(np.float32)
    valid = np.ones(len(cloud), bool)
    T_rel = _random_rigid(rng).astype(np.float32)
    S_np = roc.roc_scale_matrix(cloud, valid)

    @jax.jit
    def on_device(points, mask, pose):
        S = roc.roc_scale_matrix(points, mask)
        query = roc.query_gt_roc(points, pose, S)
        return S, query, roc.roc_to_points(query, S)

    S_j, q_j, back_j = on_device(jnp.asarray(cloud), jnp.asarray(valid), jnp.asarray(T_rel))
    np.testing.assert_allclose(np.asarray(S_j), S_np, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(q_j), roc.query_gt_roc(cloud, T_rel, S_np), atol=2e-6)
    want_back = (cloud - T_rel[:3, 3]) @ T_rel[:3, :3]
    np.testing.assert_allclose(np.asarray(back_j), want_back, atol=2e-6)


def test_query_roc_rules_drop_and_clip():
    roc_map = np.full((2, 2, 3), 0.5, np.float32)
    roc_map[0, 0] = [1.2, 0.5, 0.5]
    roc_map[0, 1] = [0.5, -0.1, 0.5]
    mask = np.array([[True, True], [True, False]])
    dropped, drop_mask = roc.apply_query_roc_rule(roc_map, mask, "drop")
    np.testing.assert_array_equal(drop_mask, [[False, False], [True, False]])
    np.testing.assert_array_equal(dropped[0, 0], 0.0)
    np.testing.assert_array_equal(dropped[1, 1], 0.0)
    np.testing.assert_array_equal(dropped[1, 0], 0.5)
    clipped, clip_mask = roc.apply_query_roc_rule(roc_map, mask, "clip")
    np.testing.assert_array_equal(clip_mask, mask)
    np.testing.assert_allclose(clipped[0, 0], [1.0, 0.5, 0.5])
    np.testing.assert_allclose(clipped[0, 1], [0.5, 0.0, 0.5])
    np.testing.assert_array_equal(clipped[1, 1], 0.0)
    # nobody survives "drop": the mask is kept whole (official training-loader rule)
    all_out = np.full((2, 2, 3), 2.0, np.float32)
    kept, kept_mask = roc.apply_query_roc_rule(all_out, mask, "drop")
    np.testing.assert_array_equal(kept_mask, mask)
    np.testing.assert_array_equal(kept[1, 1], 0.0)
    j_roc, j_mask = jax.jit(roc.apply_query_roc_rule, static_argnums=2)(
        jnp.asarray(roc_map), jnp.asarray(mask), "drop"
    )
    np.testing.assert_array_equal(np.asarray(j_mask), drop_mask)
    np.testing.assert_array_equal(np.asarray(j_roc), dropped)
    with pytest.raises(ValueError, match="^rule:"):
        roc.apply_query_roc_rule(roc_map, mask, "keep")
    with pytest.raises(ValueError, match="^mask:"):
        roc.apply_query_roc_rule(roc_map, mask[:1], "clip")
