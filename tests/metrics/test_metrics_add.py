"""ADD / ADD-S / ADD(S): hand-derived cases and float64 numpy brute force written here."""

import numpy as np
import pytest
from helpers.metric_refs import add_ref, adds_ref, pose

from o2a_jax.geometry.pose import rotation_matrix
from o2a_jax.metrics.add import (
    add_error,
    add_or_adds_error,
    adds_01d_direction,
    adds_error,
    symmetric_from_count,
)


def _random_poses(rng, count, max_angle):
    poses = []
    for _ in range(count):
        axis = rng.normal(size=3)
        t = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.6, 1.5)])
        poses.append(pose(axis, rng.uniform(0, max_angle), t))
    return np.stack(poses)


@pytest.fixture(scope="module")
def model():
    rng = np.random.default_rng(0)
    return rng.uniform(-1, 1, size=(300, 3)) * np.array([0.08, 0.05, 0.03])


def test_identity_pose_gives_zero_add_and_adds(model):
    gt = pose((1.0, 2.0, 3.0), 0.7, (0.1, -0.05, 0.9))
    assert add_error(gt, gt, model) == 0.0
    assert adds_error(gt, gt, model, direction="gt_to_est") == 0.0
    assert adds_error(gt, gt, model, direction="est_to_gt") == 0.0


def test_one_centimetre_translation_gives_add_one_centimetre(model):
    gt = pose((1.0, 0.0, 1.0), 0.4, (0.05, 0.02, 1.2))
    est = gt.copy()
    est[:3, 3] += np.array([0.006, 0.0, 0.008])  # |shift| = 1 cm
    assert add_error(est, gt, model) == pytest.approx(0.01, abs=1e-9)
    assert add_error(est, gt, model, precision="float64") == pytest.approx(0.01, abs=1e-15)
    for direction in ("gt_to_est", "est_to_gt"):
        adds = adds_error(est, gt, model, direction=direction)
        assert adds <= 0.01 + 1e-9
        assert adds == pytest.approx(adds_ref(est, gt, model, direction), abs=1e-7)


def test_flip_symmetric_box_gives_zero_adds_but_positive_add():
    rng = np.random.default_rng(1)
    half = rng.uniform(-1, 1, size=(100, 3)) * np.array([0.06, 0.04, 0.02])
    flip = np.diag([-1.0, -1.0, 1.0])  # 180 deg about z maps the point set onto itself
    box = np.concatenate([half, half @ flip.T])
    gt = pose((0.3, 1.0, 0.2), 1.1, (0.0, 0.1, 0.7))
    est = gt.copy()
    est[:3, :3] = gt[:3, :3] @ flip
    add = add_error(est, gt, box)
    assert add == pytest.approx(add_ref(est, gt, box), rel=1e-6)
    assert add > 0.03
    for direction in ("gt_to_est", "est_to_gt"):
        assert adds_error(est, gt, box, direction=direction) < 1e-7


def test_adds_directions_differ_and_match_brute_force(model):
    rng = np.random.default_rng(2)
    gt = _random_poses(rng, 5, np.pi)
    est = _random_poses(rng, 5, np.pi)
    est[:, :3, 3] = gt[:, :3, 3] + rng.normal(scale=0.02, size=(5, 3))
    g2e = adds_error(est, gt, model, direction="gt_to_est", precision="float64")
    e2g = adds_error(est, gt, model, direction="est_to_gt", precision="float64")
    want_g2e = [adds_ref(e, g, model, "gt_to_est") for e, g in zip(est, gt, strict=True)]
    want_e2g = [adds_ref(e, g, model, "est_to_gt") for e, g in zip(est, gt, strict=True)]
    np.testing.assert_allclose(g2e, want_g2e, rtol=1e-12)
    np.testing.assert_allclose(e2g, want_e2g, rtol=1e-12)
    assert np.all(np.abs(g2e - e2g) > 1e-5)


def test_adds_direction_hand_derived_on_an_uneven_line():
    # Points (0,0), (1,0), (0,3) cm; the estimate is rotated 90 deg about z (same centre), so
    # its points are (0,0), (0,1), (-3,0) cm.
    # GT->est: (0,0)->(0,0) 0; (1,0)->(0,0) or (0,1) 1; (0,3)->(0,1) 2: mean 1 cm.
    # est->GT: (0,0)->(0,0) 0; (0,1)->(0,0) or (1,0) 1; (-3,0)->(0,0) 3: mean 4/3 cm.
    pts = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.03, 0.0]])
    gt = pose(t=(0.0, 0.0, 1.0))
    est = pose((0.0, 0.0, 1.0), np.pi / 2, (0.0, 0.0, 1.0))
    g2e = adds_error(est, gt, pts, direction="gt_to_est", precision="float64")
    e2g = adds_error(est, gt, pts, direction="est_to_gt", precision="float64")
    assert g2e == pytest.approx(0.01, abs=1e-12)
    assert e2g == pytest.approx(0.04 / 3, abs=1e-12)


def test_float32_kernel_agrees_with_float64_numpy_relative_to_object_size():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-1, 1, size=(800, 3)) * np.array([0.1, 0.07, 0.05])
    size = np.linalg.norm(pts.max(0) - pts.min(0))
    gt = _random_poses(rng, 6, np.pi)
    est = gt.copy()
    est[:, :3, :3] = gt[:, :3, :3] @ np.stack(
        [rotation_matrix(rng.normal(size=3), rng.uniform(0, 0.3)) for _ in range(6)]
    )
    est[:, :3, 3] += rng.normal(scale=0.01, size=(6, 3))
    est[0] = gt[0]
    add32 = add_error(est, gt, pts)
    adds32 = adds_error(est, gt, pts)
    add64 = [add_ref(e, g, pts) for e, g in zip(est, gt, strict=True)]
    adds64 = [adds_ref(e, g, pts, "gt_to_est") for e, g in zip(est, gt, strict=True)]
    np.testing.assert_allclose(add32, add64, rtol=0, atol=1e-6 * size)
    np.testing.assert_allclose(adds32, adds64, rtol=0, atol=1e-6 * size)
    np.testing.assert_allclose(adds_error(est, gt, pts, precision="float64"), adds64, rtol=1e-12)


def test_small_chunks_give_the_same_result(model):
    rng = np.random.default_rng(4)
    gt = _random_poses(rng, 7, np.pi)
    est = _random_poses(rng, 7, np.pi)
    model = model[:40]
    kwargs = dict(direction="est_to_gt", precision="float64")
    big = adds_error(est, gt, model, **kwargs)
    small = adds_error(est, gt, model, chunk_elements=7 * model.shape[0], **kwargs)
    tiny = adds_error(est, gt, model, chunk_elements=1, **kwargs)
    np.testing.assert_allclose(small, big, rtol=1e-14)
    np.testing.assert_allclose(tiny, big, rtol=1e-14)
    np.testing.assert_allclose(
        add_error(est, gt, model, chunk_elements=5), add_error(est, gt, model), rtol=1e-6
    )


def test_batch_shape_is_preserved(model):
    rng = np.random.default_rng(5)
    gt = _random_poses(rng, 6, np.pi).reshape(2, 3, 4, 4)
    est = _random_poses(rng, 6, np.pi).reshape(2, 3, 4, 4)
    out = add_error(est, gt, model)
    assert out.shape == (2, 3)
    assert out[1, 2] == pytest.approx(add_ref(est[1, 2], gt[1, 2], model), rel=1e-6)
    assert adds_error(est[:0].reshape(0, 4, 4), gt[:0].reshape(0, 4, 4), model).shape == (0,)


def _np_half_posed(T, pts):
    T16 = T.astype(np.float16).astype(np.float64)
    p16 = pts.astype(np.float16).astype(np.float64)
    posed = p16 @ T16[:3, :3].T + T16[:3, 3]
    return posed.astype(np.float32).astype(np.float16).astype(np.float64)


def test_official_mode_uses_float16_transform_and_default_does_not(model):
    rng = np.random.default_rng(6)
    gt = _random_poses(rng, 8, np.pi)
    est = gt.copy()
    est[:, :3, 3] += rng.normal(scale=0.003, size=(8, 3))
    default = add_error(est, gt, model, precision="float64")
    official = add_error(est, gt, model, mode="official", precision="float64")
    exact = [add_ref(e, g, model) for e, g in zip(est, gt, strict=True)]
    np.testing.assert_allclose(default, exact, rtol=1e-12)
    emulated = [
        np.linalg.norm(_np_half_posed(e, model) - _np_half_posed(g, model), axis=1).mean()
        for e, g in zip(est, gt, strict=True)
    ]
    np.testing.assert_allclose(official, emulated, rtol=1e-12)
    assert np.all(np.abs(official - default) <= 5e-4)
    assert np.any(np.abs(official - default) > 1e-6)
    official_adds = adds_error(est, gt, model, mode="official", precision="float64")
    emulated_adds = []
    for e, g in zip(est, gt, strict=True):
        q, t = _np_half_posed(g, model), _np_half_posed(e, model)
        emulated_adds.append(np.linalg.norm(q[:, None] - t[None], axis=-1).min(1).mean())
    np.testing.assert_allclose(official_adds, emulated_adds, rtol=1e-12)


def test_add_or_adds_switches_on_symmetry_and_mode(model):
    rng = np.random.default_rng(7)
    gt = _random_poses(rng, 4, np.pi)
    est = _random_poses(rng, 4, np.pi)
    kw = dict(precision="float64")
    assert symmetric_from_count(1) is False and symmetric_from_count(2) is True
    assert adds_01d_direction("default") == "gt_to_est"
    assert adds_01d_direction("official") == "est_to_gt"
    np.testing.assert_array_equal(
        add_or_adds_error(est, gt, model, symmetric=False, **kw), add_error(est, gt, model, **kw)
    )
    np.testing.assert_array_equal(
        add_or_adds_error(est, gt, model, symmetric=True, **kw),
        adds_error(est, gt, model, direction="gt_to_est", **kw),
    )
    np.testing.assert_array_equal(
        add_or_adds_error(est, gt, model, symmetric=True, mode="official", **kw),
        adds_error(est, gt, model, direction="est_to_gt", mode="official", **kw),
    )


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda m: add_error(np.eye(3), np.eye(3), m), "pose_est"),
        (lambda m: add_error(np.eye(4), np.stack([np.eye(4)] * 2), m), "pose_gt"),
        (lambda m: add_error(np.eye(4), np.eye(4), m[:, :2]), "points"),
        (lambda m: add_error(np.eye(4), np.eye(4), m, mode="paper"), "mode"),
        (lambda m: add_error(np.eye(4), np.eye(4), m, precision="half"), "precision"),
        (lambda m: adds_error(np.eye(4), np.eye(4), m, direction="both"), "direction"),
        (lambda m: adds_error(np.full((4, 4), np.nan), np.eye(4), m), "pose_est"),
        (lambda m: adds_error(np.eye(4), np.eye(4), m, chunk_elements=0), "chunk_elements"),
    ],
)
def test_bad_input_raises_value_error_naming_the_argument(model, call, match):
    with pytest.raises(ValueError, match=match):
        call(model)
