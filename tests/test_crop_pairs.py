"""Crops (EVALUATION 8.3) and pair records (8.1 - 8.2) against independent computations."""

import cv2
import numpy as np
import pytest

from o2a_jax.data.crop import CropJitter, crop_window, mask_bbox, nearest_indices, square_box
from o2a_jax.data.pairs import ObjectInfo, View, make_pair_record
from o2a_jax.data.record import validate_pair_record
from o2a_jax.data.skips import QUERY_TOO_FEW_PIXELS, REF_TOO_FEW_PIXELS, SampleSkipped
from o2a_jax.geometry.camera import backproject_depth


@pytest.mark.parametrize("src", [1, 5, 64, 191, 192, 193, 250, 383, 384, 479, 480])
@pytest.mark.parametrize("out", [192, 37])
def test_nearest_indices_match_cv2_inter_nearest(src, out):
    ramp = np.tile(np.arange(src, dtype=np.float32)[None, :], (3, 1))
    expected = cv2.resize(ramp, (out, 3), interpolation=cv2.INTER_NEAREST)[0].astype(np.int64)
    np.testing.assert_array_equal(nearest_indices(src, out), expected)


def test_bbox_and_square_box_hand_derived():
    mask = np.zeros((40, 60), bool)
    mask[10:21, 5:31] = True  # columns 5..30, rows 10..20
    assert mask_bbox(mask) == (5, 10, 31, 21)
    # w = 26, h = 11, centre (18.0, 15.5) -> (18, 15); s = int(1.2 * 26) = int(31.2) = 31.
    assert square_box(mask_bbox(mask), 1.2) == (18, 15, 31)
    assert square_box((0, 0, 1000, 10), 1.5) == (500, 5, 480)  # side capped at 480
    # Jitter: side 31.2 * 1.1 = 34.32; centre + 0.1 * 34.32.
    assert square_box(mask_bbox(mask), 1.2, jitter=CropJitter(0.1, -0.1, 1.1)) == (21, 12, 34)


def _random_image(rng, h, w):
    return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_train_crop_equals_cv2_resize_of_clipped_window():
    rng = np.random.default_rng(0)
    image = _random_image(rng, 90, 120)
    mask = np.zeros((90, 120), bool)
    mask[60:88, 95:118] = True  # near the bottom-right border: window gets clipped
    cx, cy, s = square_box(mask_bbox(mask), 1.2)
    x_lo, x_hi = max(cx - s // 2, 0), min(cx + s // 2, 120)
    y_lo, y_hi = max(cy - s // 2, 0), min(cy + s // 2, 90)
    expected = cv2.resize(image[y_lo:y_hi, x_lo:x_hi], (48, 48), interpolation=cv2.INTER_NEAREST)
    window = crop_window(mask, ratio=1.2, out_size=48, mode="train")
    np.testing.assert_array_equal(window.apply(image), expected)
    assert (window.x0, window.y0, window.width, window.height) == (
        x_lo,
        y_lo,
        x_hi - x_lo,
        y_hi - y_lo,
    )


def test_test_crop_equals_cv2_resize_of_zero_canvas():
    rng = np.random.default_rng(1)
    image = _random_image(rng, 70, 80)
    mask = np.zeros((70, 80), bool)
    mask[2:30, 1:26] = True  # near the top-left border: canvas padded on two sides
    cx, cy, s = square_box(mask_bbox(mask), 1.5)
    canvas = np.zeros((s, s, 3), np.uint8)
    for r in range(s):
        for c in range(s):
            y, x = cy - s // 2 + r, cx - s // 2 + c
            if r < 2 * (s // 2) and c < 2 * (s // 2) and 0 <= y < 70 and 0 <= x < 80:
                canvas[r, c] = image[y, x]
    expected = cv2.resize(canvas, (64, 64), interpolation=cv2.INTER_NEAREST)
    window = crop_window(mask, ratio=1.5, out_size=64, mode="test")
    np.testing.assert_array_equal(window.apply(image), expected)
    assert (window.width, window.height) == (s, s)


def _plane_depth(h, w, z0, slope):
    rows, cols = np.mgrid[0:h, 0:w]
    return (z0 + slope * (cols - w / 2) + 0.5 * slope * (rows - h / 2)).astype(np.float32)


def test_crop_intrinsics_backprojection_equals_cropped_point_map():
    K = np.array([[300.0, 0.0, 155.0], [0.0, 310.0, 162.0], [0.0, 0.0, 1.0]])
    depth = _plane_depth(320, 320, 0.8, 0.0005)
    mask = np.zeros((320, 320), bool)
    mask[80:240, 80:240] = True  # s = int(1.2 * 160) = 192 -> 192-px window, out 96: scale 2
    points, valid = backproject_depth(depth, K, mask)
    window = crop_window(mask, ratio=1.2, out_size=96, mode="train")
    assert (window.width, window.height) == (192, 192)
    crop_points, _ = backproject_depth(
        window.apply(depth), window.intrinsics(K), window.apply(mask)
    )
    np.testing.assert_allclose(crop_points, window.apply(points), atol=1e-6)


def _pose(rotvec, t):
    R, _ = cv2.Rodrigues(np.asarray(rotvec, np.float64))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _view(rng, depth, mask, K, pose):
    h, w = depth.shape
    return View(rgb=_random_image(rng, h, w), depth=depth, mask=mask, K=K, pose=pose)


def _expected_query_roc(ref: View, query: View) -> tuple[np.ndarray, np.ndarray]:
    """EVALUATION 8.1 - 8.2 in float64 numpy: (full-res query ROC, kept mask), rule 'drop'."""

    def backproject(view):
        h, w = view.depth.shape
        v, u = np.mgrid[0:h, 0:w]
        z = view.depth.astype(np.float64)
        keep = view.mask & (z >= 0.001)
        pix = np.stack([u, v, np.ones_like(u)], -1).astype(np.float64)
        return (pix @ np.linalg.inv(view.K).T) * z[..., None], keep

    p_ref, m_ref = backproject(ref)
    cloud = p_ref[m_ref]
    centre = (cloud.max(0) + cloud.min(0)) / 2
    s = 1.0 / (1.1 * (cloud.max(0) - cloud.min(0)).max())
    rel = query.pose @ np.linalg.inv(ref.pose)
    p_q, m_q = backproject(query)
    inv = np.linalg.inv(rel)
    in_ref = p_q @ inv[:3, :3].T + inv[:3, 3]
    roc = s * (in_ref - centre) + 0.5
    kept = m_q & np.all((roc >= 0) & (roc <= 1), axis=-1)
    return np.where(kept[..., None], roc, 0.0), kept


def _pair_views(rng):
    K = np.array([[200.0, 0.0, 64.0], [0.0, 200.0, 60.0], [0.0, 0.0, 1.0]])
    ref_mask = np.zeros((120, 128), bool)
    ref_mask[30:90, 40:100] = True
    q_mask = np.zeros((120, 128), bool)
    q_mask[20:100, 30:110] = True
    q_depth = _plane_depth(120, 128, 0.7, 0.001)
    q_depth[50, 60] = 0.0  # a hole in the query depth
    ref = _view(
        rng,
        _plane_depth(120, 128, 0.75, -0.0008),
        ref_mask,
        K,
        _pose([0.1, 0.2, 0.3], [0.01, -0.02, 0.75]),
    )
    query = _view(rng, q_depth, q_mask, K, _pose([0.3, -0.1, 0.05], [-0.02, 0.01, 0.7]))
    return ref, query


def test_pair_record_query_roc_matches_independent_computation():
    ref, query = _pair_views(np.random.default_rng(2))
    record = make_pair_record(
        ref, query, ObjectInfo(obj_id=3, diameter_m=0.1), crop_size=64, max_symmetries=4
    )
    validate_pair_record(record, crop_size=64, max_symmetries=4)
    roc, kept = _expected_query_roc(ref, query)
    assert 50 <= kept.sum() < query.mask.sum()  # the drop rule removed some pixels, kept enough
    x1, y1 = np.argmax(kept.any(0)), np.argmax(kept.any(1))
    x2, y2 = len(kept[0]) - np.argmax(kept.any(0)[::-1]), len(kept) - np.argmax(kept.any(1)[::-1])
    w, h = x2 - x1, y2 - y1
    cx, cy, s = int(x1 + w / 2), int(y1 + h / 2), int(1.2 * max(w, h))
    ys, xs = slice(max(cy - s // 2, 0), cy + s // 2), slice(max(cx - s // 2, 0), cx + s // 2)
    want_roc = cv2.resize(roc[ys, xs], (64, 64), interpolation=cv2.INTER_NEAREST)
    want_mask = cv2.resize(kept[ys, xs].astype(np.uint8), (64, 64), interpolation=cv2.INTER_NEAREST)
    np.testing.assert_array_equal(record["query_mask"], want_mask.astype(bool))
    np.testing.assert_allclose(record["query_roc"], want_roc, atol=2e-6)
    np.testing.assert_allclose(record["rel_pose"], query.pose @ np.linalg.inv(ref.pose), atol=1e-6)
    assert record["sym_count"] == 1 and record["obj_id"] == 3
    ref_roc = record["ref_roc"][record["ref_mask"]]
    assert ref_roc.min() >= 0.045 - 1e-6 and ref_roc.max() <= 0.955 + 1e-6
    assert not record["query_points"][~record["query_mask"]].any()


def test_pair_record_symmetries_in_metres_padded():
    ref, query = _pair_views(np.random.default_rng(3))
    info = {
        "diameter": 100.0,
        "symmetries_discrete": [[-1, 0, 0, 10, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]],
    }
    record = make_pair_record(ref, query, ObjectInfo(1, 0.1, info), crop_size=32, max_symmetries=3)
    assert record["sym_count"] == 2
    np.testing.assert_allclose(record["sym_transforms"][1][:3, 3], [0.01, 0.0, 0.0])
    np.testing.assert_array_equal(record["sym_transforms"][2], np.eye(4))


def test_too_few_pixels_raise_counted_skip_reasons():
    ref, query = _pair_views(np.random.default_rng(4))
    small = np.zeros_like(query.mask)
    small[40:45, 40:45] = True  # 25 pixels
    with pytest.raises(SampleSkipped) as err:
        make_pair_record(
            ref, View(query.rgb, query.depth, small, query.K, query.pose), ObjectInfo(1)
        )
    assert err.value.reason == QUERY_TOO_FEW_PIXELS
    with pytest.raises(SampleSkipped) as err:
        make_pair_record(
            View(ref.rgb, ref.depth, np.zeros_like(small), ref.K, ref.pose), query, ObjectInfo(1)
        )
    assert err.value.reason == REF_TOO_FEW_PIXELS
