"""Pose utilities (inverse, composition, relative pose, errors) and BOP symmetry sets."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from o2a_jax.geometry import pose, symmetry


def _random_pose(rng, scale=1.0):
    T = np.eye(4)
    T[:3, :3] = scale * pose.random_rotation(rng)
    T[:3, 3] = rng.uniform(-0.3, 0.3, size=3) + [0, 0, 0.8]
    return T


def test_rotation_matrix_hand_cases_and_properties():
    quarter = pose.rotation_matrix(np.array([0.0, 0.0, 2.0]), math.pi / 2)
    np.testing.assert_allclose(quarter @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-12)
    np.testing.assert_allclose(quarter @ [0, 1.0, 0], [-1.0, 0, 0], atol=1e-12)
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(5, 3))
    angles = rng.uniform(-3, 3, size=5)
    R = pose.rotation_matrix(axes, angles)
    np.testing.assert_allclose(
        R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    unit = axes / np.linalg.norm(axes, axis=-1, keepdims=True)
    np.testing.assert_allclose(np.einsum("bij,bj->bi", R, unit), unit, atol=1e-12)
    np.testing.assert_allclose(
        pose.rotation_error_deg(R, np.eye(3)), np.degrees(np.abs(angles)), atol=1e-6
    )


def test_invert_compose_transform_points_against_numpy_linear_algebra():
    rng = np.random.default_rng(1)
    T = np.stack([_random_pose(rng) for _ in range(3)])
    np.testing.assert_allclose(pose.invert_rigid(T), np.linalg.inv(T), atol=1e-12)
    np.testing.assert_allclose(
        pose.compose(T, pose.invert_rigid(T)), np.broadcast_to(np.eye(4), T.shape), atol=1e-12
    )
    points = rng.normal(size=(3, 7, 3))
    got = pose.transform_points(T, points)
    for b in range(3):
        homog = np.c_[points[b], np.ones(7)] @ T[b].T
        np.testing.assert_allclose(got[b], homog[:, :3], atol=1e-12)
    single = pose.transform_points(T[0], points.reshape(3, 7, 3))
    np.testing.assert_allclose(single[1], (np.c_[points[1], np.ones(7)] @ T[0].T)[:, :3])
    with pytest.raises(ValueError, match="^T:"):
        pose.transform_points(np.eye(3), points)
    with pytest.raises(ValueError, match="^points:"):
        pose.transform_points(T, points[..., :2])


def test_relative_pose_cancels_a_scale_baked_into_object_poses():
    rng = np.random.default_rng(2)
    obj = _random_pose(rng)
    cam_ref, cam_q = _random_pose(rng), _random_pose(rng)  # world -> camera
    scaled_obj = obj @ np.diag([0.3, 0.3, 0.3, 1.0])
    T_ref, T_q = cam_ref @ scaled_obj, cam_q @ scaled_obj
    T_rel = pose.relative_pose(T_ref, T_q)
    np.testing.assert_allclose(T_rel, cam_q @ np.linalg.inv(cam_ref), atol=1e-12)
    unscaled = pose.remove_scale(T_ref)
    np.testing.assert_allclose(unscaled[:3, :3], (cam_ref @ obj)[:3, :3], atol=1e-12)
    np.testing.assert_array_equal(unscaled[:3, 3], T_ref[:3, 3])


def test_remove_scale_keeps_translation_and_makes_a_rotation():
    rng = np.random.default_rng(3)
    T = _random_pose(rng, scale=2.5)
    clean = pose.remove_scale(T)
    np.testing.assert_allclose(clean[:3, :3], T[:3, :3] / 2.5, atol=1e-12)
    np.testing.assert_array_equal(clean[:3, 3], T[:3, 3])
    np.testing.assert_array_equal(clean[3], [0, 0, 0, 1])


def test_pose_errors_numbers_and_numpy_jax_agreement():
    rng = np.random.default_rng(4)
    R_gt = _random_pose(rng)[:3, :3]
    R_est = pose.rotation_matrix(np.array([1.0, 2.0, 3.0]), math.radians(7.0)) @ R_gt
    assert pose.rotation_error_deg(R_est, R_gt) == pytest.approx(7.0, abs=1e-9)
    assert pose.rotation_error_deg(R_gt, R_gt, eps=1e-12) >= 0
    assert pose.translation_error(np.array([0.1, 0.2, 0.3]), np.array([0.1, 0.2, 0.34])) == (
        pytest.approx(0.04)
    )
    T_est, T_gt = _random_pose(rng), _random_pose(rng)
    for fn in (pose.rotation_error_deg, pose.translation_error):
        want = fn(T_est, T_gt)
        got = jax.jit(fn)(jnp.asarray(T_est, jnp.float32), jnp.asarray(T_gt, jnp.float32))
        assert isinstance(got, jax.Array)
        np.testing.assert_allclose(
            float(got), want, rtol=1e-4, atol=1e-2 if fn is pose.rotation_error_deg else 1e-6
        )
    with pytest.raises(ValueError, match="^R_gt:"):
        pose.rotation_error_deg(R_est, np.eye(2))


# --- symmetries ----------------------------------------------------------------------------

FLIP_X = [1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 20.0, 0, 0, 0, 1]  # 180 deg about x, t_z = 20 mm
MODEL_INFO = {
    "diameter": 100.0,
    "symmetries_discrete": [FLIP_X],
    "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 10.0]}],
}


CYLINDER_RADIUS = 0.03
CYLINDER_RINGS = np.array([0.0, 0.005, 0.01, 0.015, 0.02])


def _cylinder_points(rng, n=400):
    """Points (m) on rings of a cylinder about z, z in [0, 20] mm: invariant to both symmetries."""
    theta = rng.uniform(0, 2 * np.pi, n)
    z = rng.choice(CYLINDER_RINGS, size=n)
    return np.stack([CYLINDER_RADIUS * np.cos(theta), CYLINDER_RADIUS * np.sin(theta), z], -1)


def _set_distance(a, b):
    """Max over a of the distance to the nearest point of b (m)."""
    return np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1)).min(1).max()


def test_symmetry_set_count_order_and_composition():
    transforms, count = symmetry.symmetry_transforms(MODEL_INFO)
    assert count == 2 * 63 and transforms.shape == (126, 4, 4)
    assert transforms.dtype == np.float32
    np.testing.assert_allclose(transforms[0], np.eye(4), atol=1e-7)
    flip = np.array(FLIP_X, float).reshape(4, 4)
    flip[:3, 3] *= 1e-3
    np.testing.assert_allclose(transforms[63], flip, atol=1e-7)  # C_0 o D_1, discrete outermost
    step = 2 * np.pi / 63
    rot = pose.rotation_matrix(np.array([0, 0, 1.0]), 5 * step)
    c5 = np.eye(4)
    c5[:3, :3] = rot
    c5[:3, 3] = np.array([0, 0, 0.01]) - rot @ [0, 0, 0.01]
    np.testing.assert_allclose(transforms[5], c5, atol=1e-6)
    np.testing.assert_allclose(transforms[63 + 5], c5 @ flip, atol=1e-6)
    assert symmetry.symmetry_transforms(MODEL_INFO, max_sym_disc_step=0.01)[1] == 2 * 315


def test_every_symmetry_maps_a_symmetric_shape_onto_itself():
    rng = np.random.default_rng(5)
    points = _cylinder_points(rng)
    transforms, count = symmetry.symmetry_transforms(MODEL_INFO)
    real = transforms[:count].astype(np.float64)
    moved = np.einsum("sij,nj->sni", real[:, :3, :3], points) + real[:, None, :3, 3]
    np.testing.assert_allclose(np.hypot(moved[..., 0], moved[..., 1]), CYLINDER_RADIUS, atol=1e-6)
    ring_gap = np.abs(moved[..., 2:3] - CYLINDER_RINGS).min(-1)
    assert ring_gap.max() < 1e-6  # every point lands on one of the rings
    # a box flipped about z by 180 deg maps onto itself, a 90 deg turn of a 2:1 box does not
    box = rng.uniform(-1, 1, size=(300, 3)) * [0.04, 0.02, 0.01]
    corners = np.array(
        [[sx * 0.04, sy * 0.02, sz * 0.01] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    )
    half_turn = [-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]
    quarter_turn = [0, -1, 0, 0, 1, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]
    (box_t, box_n) = symmetry.symmetry_transforms({"symmetries_discrete": [half_turn]})
    assert box_n == 2
    for T in box_t[:box_n]:
        moved = corners @ T[:3, :3].T + T[:3, 3]
        assert _set_distance(moved, corners) < 1e-7
        assert np.all(np.abs(box @ T[:3, :3].T) <= [0.04, 0.02, 0.01])
    (bad_t, _) = symmetry.symmetry_transforms({"symmetries_discrete": [quarter_turn]})
    assert _set_distance(corners @ bad_t[1, :3, :3].T, corners) > 0.01


def test_symmetry_padding_and_errors_name_the_object():
    transforms, count = symmetry.symmetry_transforms({"symmetries_discrete": [FLIP_X]}, max_count=5)
    assert count == 2 and transforms.shape == (5, 4, 4)
    np.testing.assert_array_equal(transforms[2:], np.broadcast_to(np.eye(4), (3, 4, 4)))
    with pytest.raises(ValueError, match="^obj_000007: needs 126"):
        symmetry.symmetry_transforms(MODEL_INFO, max_count=64, name="obj_000007")
    bad_entries = [
        {"symmetries_discrete": [[1, 0, 0]]},
        {"symmetries_discrete": [[2, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]},
        {"symmetries_continuous": [{"axis": [0, 0, 0], "offset": [0, 0, 0]}]},
        {"symmetries_continuous": [{"axis": [0, 0, 1]}]},
    ]
    for entry in bad_entries:
        with pytest.raises(ValueError, match="^obj_000003: symmetries_"):
            symmetry.symmetry_transforms(entry, name="obj_000003")


def test_no_symmetry_gives_identity_and_is_symmetric_flag():
    transforms, count = symmetry.symmetry_transforms({"diameter": 50.0})
    assert count == 1
    np.testing.assert_array_equal(transforms[0], np.eye(4))
    assert not symmetry.is_symmetric({"diameter": 50.0, "symmetries_discrete": []})
    assert symmetry.is_symmetric({"symmetries_continuous": MODEL_INFO["symmetries_continuous"]})
    assert symmetry.is_symmetric({"symmetries_discrete": [FLIP_X]})
