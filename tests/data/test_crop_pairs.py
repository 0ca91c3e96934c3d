"""Crops (docs/evaluation.md §8.3) and pair records (8.1 - 8.2) against independent computations."""

import cv2
import numpy as np
import pytest

from o2a_jax.config import ConfigError
from o2a_jax.data.config import DataConfig
from o2a_jax.data.crop import CropJitter, crop_window, mask_bbox, nearest_indices, square_box
from o2a_jax.data.loader import PairLoader
from o2a_jax.data.pairs import ObjectInfo, View, make_pair_record
from o2a_jax.data.record import MAX_SYMMETRIES, validate_pair_record
from o2a_jax.data.record_settings import RecordSettings
from o2a_jax.data.skips import (
    QUERY_TOO_FEW_PIXELS,
    REF_TOO_FEW_PIXELS,
    SYMMETRIES_OVER_PADDING,
    SampleSkipped,
    SkipCounter,
)
from o2a_jax.data.synthetic.config import SyntheticConfig
from o2a_jax.data.synthetic.generator import SyntheticPairSource
from o2a_jax.data.view_source import ViewPair, ViewSource
from o2a_jax.geometry.camera import backproject_depth
from o2a_jax.geometry.pose import relative_pose
from o2a_jax.geometry.roc import (
    apply_query_roc_rule,
    points_to_roc,
    query_gt_roc,
    roc_scale_matrix,
)
from o2a_jax.geometry.symmetry import symmetry_transforms
from o2a_jax.render.rasterizer import NumpyRasterizer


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
    """evaluation.md §8.1-8.2 in float64 numpy: (full-res query ROC, kept mask), rule 'drop'."""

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


def test_a_tless_symmetry_set_fits_the_default_record():
    # T-LESS objects 1-4: one discrete and one continuous symmetry = 2 x 63 transforms at the
    # loss's step 0.05; the default padded axis (data.record.MAX_SYMMETRIES) holds them.
    ref, query = _pair_views(np.random.default_rng(5))
    info = {
        "diameter": 100.0,
        "symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]],
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
    }
    record = make_pair_record(ref, query, ObjectInfo(1, 0.1, info), crop_size=32)
    assert record["sym_count"] == 126 == 2 * int(np.ceil(np.pi / 0.05))
    assert record["sym_transforms"].shape == (MAX_SYMMETRIES, 4, 4) and MAX_SYMMETRIES >= 126
    np.testing.assert_array_equal(record["sym_transforms"][126:], np.tile(np.eye(4), (2, 1, 1)))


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


# ---------------------------------------------------------------------------------------------
# Fast path (mask boxes, cached symmetries) against the straightforward full-frame pipeline.


def _full_frame_crop(window, image):
    """Crop by broadcast fancy indexing of the whole image; padding (index -1) reads 0."""
    image = np.asarray(image)
    out = image[np.maximum(window.rows, 0)[:, None], np.maximum(window.cols, 0)[None, :]]
    out[window.rows < 0] = 0
    out[:, window.cols < 0] = 0
    return out


def _full_frame_record(ref, query, obj, *, crop_size, crop_ratio=1.2, crop_mode="train",
                       roc_rule="drop", max_symmetries=8, outlier=None, ref_jitter=None,
                       query_jitter=None):  # fmt: skip
    """docs/evaluation.md §8.1-8.3 on whole frames: every map back-projected, S from the full-frame
    masked cloud, ROC on every pixel, crops of full-frame maps, symmetries recomputed."""

    def points_of(view):
        points, valid = backproject_depth(view.depth, view.K, view.mask)
        if outlier is not None:
            z = view.depth[valid]
            valid = valid & (np.abs(view.depth - z.mean()) <= outlier)
            points = np.where(valid[..., None], points, np.float32(0))
        return points, valid

    ref_points, ref_valid = points_of(ref)
    S = roc_scale_matrix(ref_points, ref_valid)
    ref_roc = np.where(ref_valid[..., None], points_to_roc(ref_points, S), np.float32(0))
    rel = relative_pose(np.asarray(ref.pose, np.float64), np.asarray(query.pose, np.float64))
    q_points, q_valid = points_of(query)
    q_roc = query_gt_roc(q_points.astype(np.float64), rel, S.astype(np.float64))
    q_roc, q_mask = apply_query_roc_rule(q_roc, q_valid, roc_rule)
    q_points = np.where(q_mask[..., None], q_points, np.float32(0))
    kw = {"ratio": crop_ratio, "out_size": crop_size, "mode": crop_mode}
    ref_win = crop_window(ref_valid, jitter=ref_jitter, **kw)
    q_win = crop_window(q_mask, jitter=query_jitter, **kw)
    if obj.models_info is None:
        syms, count = np.tile(np.eye(4, dtype=np.float32), (max_symmetries, 1, 1)), 1
    else:
        syms, count = symmetry_transforms(obj.models_info, max_count=max_symmetries)
    f32 = np.float32
    return {
        "ref_rgb": _full_frame_crop(ref_win, ref.rgb).astype(f32) / f32(255),
        "ref_mask": _full_frame_crop(ref_win, ref_valid),
        "ref_points": _full_frame_crop(ref_win, ref_points),
        "ref_roc": _full_frame_crop(ref_win, ref_roc),
        "ref_K": ref_win.intrinsics(ref.K).astype(f32),
        "query_rgb": _full_frame_crop(q_win, query.rgb).astype(f32) / f32(255),
        "query_mask": _full_frame_crop(q_win, q_mask),
        "query_points": _full_frame_crop(q_win, q_points),
        "query_roc": _full_frame_crop(q_win, q_roc).astype(f32),
        "query_K": q_win.intrinsics(query.K).astype(f32),
        "roc_scale": S.astype(f32),
        "rel_pose": rel.astype(f32),
        "sym_transforms": syms,
        "sym_count": np.int32(count),
    }


def _assert_records_match(got, want):
    for key, value in want.items():
        if value.dtype == bool or np.issubdtype(value.dtype, np.integer):
            np.testing.assert_array_equal(got[key], value, err_msg=key)
        else:
            assert got[key].dtype == np.float32, key
            np.testing.assert_allclose(got[key], value, rtol=0, atol=1e-6, err_msg=key)


def _blob_views(rng, h=96, w=112):
    """Two views with irregular masks (one touching the image border), depth holes, +inf
    background depth and a skewed K."""
    K = np.array([[150.0, 0.7, 57.0], [0.0, 155.0, 45.5], [0.0, 0.0, 1.0]])
    rows, cols = np.mgrid[0:h, 0:w]
    views = []
    for (cy, cx, r), z0, pose in (
        ((40, 50, 22), 0.55, _pose([0.2, -0.1, 0.4], [0.01, 0.0, 0.55])),
        ((70, 100, 26), 0.6, _pose([-0.3, 0.5, 0.1], [-0.01, 0.02, 0.6])),
    ):
        wobble = 1.0 + 0.25 * np.sin(3.0 * np.arctan2(rows - cy, cols - cx))
        mask = np.hypot(rows - cy, cols - cx) < r * wobble
        depth = (z0 + 0.04 * np.hypot(rows - cy, cols - cx) / r).astype(np.float32)
        depth[rng.random((h, w)) < 0.03] = 0.0  # holes
        depth[mask & (rng.random((h, w)) < 0.02)] = z0 + 0.3  # depth outliers on the object
        depth[~mask & (rng.random((h, w)) < 0.5)] = np.inf  # background without depth
        views.append(_view(rng, depth, mask, K, pose))
    return views


SYM_INFO = {
    "diameter": 80.0,
    "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [1.0, -2.0, 0.0]}],
}


@pytest.mark.parametrize(
    "kw",
    [
        {"crop_size": 40},
        {"crop_size": 64, "crop_mode": "test", "crop_ratio": 1.5, "roc_rule": "clip"},
        {"crop_size": 48, "outlier": 0.1, "crop_mode": "test", "crop_ratio": 1.5},
        {
            "crop_size": 32,
            "ref_jitter": CropJitter(0.3, -0.2, 1.6),
            "query_jitter": CropJitter(-0.25, 0.4, 0.7),
        },
    ],
)
def test_mask_box_pair_record_equals_full_frame_pipeline(kw):
    ref, query = _blob_views(np.random.default_rng(7))
    obj = ObjectInfo(5, 0.08, SYM_INFO)
    call = dict(kw)
    outlier = call.pop("outlier", None)
    got = make_pair_record(ref, query, obj, max_symmetries=64, depth_outlier_filter=outlier, **call)
    want = _full_frame_record(ref, query, obj, max_symmetries=64, **kw)
    _assert_records_match(got, want)
    # S from the box's masked cloud is the full-frame S exactly, not just within tolerance.
    np.testing.assert_array_equal(got["roc_scale"], want["roc_scale"])
    assert got["query_mask"].any() and got["ref_mask"].any()


def test_synthetic_stream_records_equal_full_frame_pipeline():
    cfg = SyntheticConfig(
        seed=5,
        num_objects=6,
        image_size=96,
        max_triangles=400,
        min_visible_pixels=80,
        symmetric_fraction=0.5,
    )
    source = SyntheticPairSource(cfg, "train", settings=RecordSettings(crop_size=48))
    for index in range(3):
        pair = source.generate(index)
        obj = source.object_info(int(pair.record["obj_id"]))
        want = _full_frame_record(
            pair.ref.view, pair.query.view, obj, crop_size=48, max_symmetries=MAX_SYMMETRIES
        )
        _assert_records_match(pair.record, want)


@pytest.mark.parametrize("mode", ["train", "test"])
def test_crop_of_mask_box_sub_image_equals_crop_of_full_image(mode):
    rng = np.random.default_rng(8)
    image = np.zeros((50, 70, 3), np.float32)
    image[30:50, 52:70] = rng.random((20, 18, 3))  # object box at the bottom-right corner
    mask = image.any(-1)
    window = crop_window(mask, ratio=1.6, out_size=24, mode=mode)
    assert (window.rows < 0).any() or mode == "train"  # test canvas runs past the image
    want = _full_frame_crop(window, image)
    np.testing.assert_array_equal(window.apply(image), want)
    np.testing.assert_array_equal(window.apply(image[30:50, 52:70], (52, 30)), want)
    np.testing.assert_array_equal(window.apply(mask[30:, 52:], (52, 30)), want.any(-1))
    empty = window.apply(np.ones((0, 0), bool), (0, 0))
    assert empty.shape == (24, 24) and not empty.any()


def test_symmetries_are_computed_once_per_object_and_records_own_their_copy():
    ref, query = _pair_views(np.random.default_rng(9))
    obj = ObjectInfo(2, 0.08, SYM_INFO)
    first = make_pair_record(ref, query, obj, crop_size=16, max_symmetries=64)
    cached, count = obj.symmetries(64, 0.05)
    assert obj.symmetries(64, 0.05)[0] is cached and not cached.flags.writeable
    want, want_count = symmetry_transforms(SYM_INFO, max_count=64)
    np.testing.assert_array_equal(cached, want)
    assert count == want_count == 63
    first["sym_transforms"][1] = 0.0  # a consumer editing its record ...
    second = make_pair_record(ref, query, obj, crop_size=16, max_symmetries=64)
    np.testing.assert_array_equal(second["sym_transforms"], want)  # ... leaves the cache intact
    assert obj.symmetries(32, 0.1)[1] == 32  # another step: its own entry


def test_invalid_depth_outside_the_mask_still_raises_naming_the_view():
    ref, query = _pair_views(np.random.default_rng(10))
    depth = query.depth.copy()
    depth[0, 0] = np.nan  # far outside the query mask's box
    bad = View(query.rgb, depth, query.mask, query.K, query.pose)
    with pytest.raises(ValueError, match="query_view.depth"):
        make_pair_record(ref, bad, ObjectInfo(1), crop_size=16)


def test_eval_builds_every_query_with_one_pixel_as_the_official_loaders():
    # Training drops queries under 50 pixels; evaluation must score them (the official test
    # loaders keep every query with >= 1 pixel), so a 20-pixel query is built with the
    # protocols' settings and only a query without any pixel is a (counted) skip.
    from o2a_jax.eval.protocols import get_protocol

    ref, query = _pair_views(np.random.default_rng(6))
    small = np.zeros_like(query.mask)
    small[40:44, 50:55] = True  # 20 pixels
    tiny_query = View(query.rgb, query.depth, small, query.K, query.pose)
    obj = ObjectInfo(1, 0.1)
    with pytest.raises(SampleSkipped):
        make_pair_record(ref, tiny_query, obj, crop_size=32)  # the training default: 50
    for name in ("linemod", "ycbv", "synthetic"):
        settings = get_protocol(name).record_settings(crop_size=32)
        record = make_pair_record(ref, tiny_query, obj, settings)
        assert int(record["query_mask"].sum()) > 0, name  # (the crop zooms in on the object)
        empty = View(query.rgb, query.depth, np.zeros_like(small), query.K, query.pose)
        with pytest.raises(SampleSkipped, match=QUERY_TOO_FEW_PIXELS):
            make_pair_record(ref, empty, obj, settings)


# A set of 2 x 63 = 126 transforms at step 0.05: over a padding of 100, inside the default 128.
OVER_100 = {
    "symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]],
    "symmetries_continuous": [{"axis": [1, 0, 0], "offset": [0, 0, 0]}],
}


class _TwoPairs(ViewSource):
    """Pair 0 of an object whose symmetry set overflows a padding of 100, pair 1 of a plain one."""

    def __init__(self, settings: RecordSettings) -> None:
        self.settings, self.skips = settings, SkipCounter()
        self.ref, self.query = _pair_views(np.random.default_rng(12))
        self.objects = (ObjectInfo(7, 0.1, OVER_100), ObjectInfo(8, 0.1))

    def __len__(self) -> int:
        return 2

    def view_pair(self, index: int) -> ViewPair:
        return ViewPair(self.ref, self.query, self.objects[index])


def test_training_counts_a_symmetry_set_over_the_padding_as_a_skip_and_goes_on():
    settings = RecordSettings(crop_size=16, max_symmetries=100)
    source = _TwoPairs(settings)
    with pytest.raises(SampleSkipped, match="126 symmetry transforms .* > max_symmetries 100"):
        source[0]
    with PairLoader(source, global_batch_size=2, shuffle=False, prefetch=0, num_epochs=1) as ld:
        batch = next(ld)
        assert ld.skips == {SYMMETRIES_OVER_PADDING: 1}
    assert batch["obj_id"].tolist() == [8, 8]  # the skipped position takes the next pair
    assert source[1]["sym_count"] == 1
    # the padding that holds the set: the record carries all of it
    full = make_pair_record(source.ref, source.query, source.objects[0], crop_size=16)
    want, count = symmetry_transforms(OVER_100)
    assert full["sym_count"] == count == 126
    np.testing.assert_array_equal(full["sym_transforms"][:126], want)


def test_evaluation_builds_a_symmetry_set_over_the_padding_with_the_identity_alone():
    from o2a_jax.eval.runner import PairMeta
    from o2a_jax.eval.view_eval_source import ViewEvalSource

    class _Eval(ViewEvalSource):
        def meta(self, index):
            return PairMeta(obj_id=7)

        def object_models(self):
            return {}

    views = _TwoPairs(RecordSettings(crop_size=16, max_symmetries=100))
    pair = _Eval(views, views.settings)[0]  # built, not skipped
    assert pair.record["sym_count"] == 1
    np.testing.assert_array_equal(pair.record["sym_transforms"], np.tile(np.eye(4), (100, 1, 1)))
    with pytest.raises(ConfigError, match="RecordSettings.symmetry_overflow"):
        RecordSettings(symmetry_overflow="truncate")


def test_training_config_refuses_the_identity_only_symmetry_rule():
    # an identity-only set would silently train the symmetry loss on one transform
    with pytest.raises(ConfigError, match="DataConfig.symmetry_overflow: 'identity', expected"):
        DataConfig(symmetry_overflow="identity")
    assert DataConfig().symmetry_overflow == "skip"


class _CountingRasterizer(NumpyRasterizer):
    def __init__(self) -> None:
        super().__init__()
        self.calls = 0

    def render(self, *args, **kwargs):
        self.calls += 1
        return super().render(*args, **kwargs)


class _OverflowingGenerator(SyntheticPairSource):
    """Every object carries OVER_100's 126 symmetry transforms."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.infos: dict[int, ObjectInfo] = {}  # one per object, as the generator keeps them

    def object_info(self, obj_id: int) -> ObjectInfo:
        if obj_id not in self.infos:
            self.infos[obj_id] = ObjectInfo(obj_id, self.object(obj_id).diameter_m, OVER_100)
        return self.infos[obj_id]


def _overflowing_generator(split: str) -> _OverflowingGenerator:
    config = SyntheticConfig(
        seed=3, num_objects=8, image_size=96, max_triangles=600, num_pairs=2, num_heldout_pairs=2
    )
    settings = RecordSettings(crop_size=16, max_symmetries=100)
    return _OverflowingGenerator(config, split, settings=settings, renderer=_CountingRasterizer())


def test_synthetic_generator_skips_an_over_padding_set_at_once_with_its_own_reason():
    generator = _overflowing_generator("train")
    with pytest.raises(SampleSkipped, match="126 symmetry transforms") as err:
        generator[0]
    assert err.value.reason == SYMMETRIES_OVER_PADDING  # not object_not_visible after retries
    assert generator.renderer.calls == 0  # nothing rendered, no retry


def test_synthetic_eval_source_builds_an_over_padding_set_with_the_identity_alone():
    from o2a_jax.eval.protocols import get_protocol
    from o2a_jax.eval.synthetic_source import SyntheticEvalSource

    generator = _overflowing_generator("heldout")
    source = SyntheticEvalSource(generator, get_protocol("synthetic"))
    for index in range(len(source)):
        record = source[index].record  # built, not skipped
        assert record["sym_count"] == 1
        np.testing.assert_array_equal(record["sym_transforms"], np.tile(np.eye(4), (100, 1, 1)))
    assert generator.settings.symmetry_overflow == "skip"  # the caller's source is unchanged


def test_a_one_pixel_box_gets_the_two_pixel_window_that_holds_it():
    # w = h = 1: centre (x + 0.5) -> x, side int(1.5) = 1 -> 2; window [x - 1, x + 1) holds x.
    assert square_box((5, 7, 6, 8), 1.5) == (5, 7, 2)
    assert square_box((5, 7, 6, 8), 1.2) == (5, 7, 2)
    assert square_box((5, 7, 7, 9), 1.2) == (6, 8, 2)  # a 2-pixel box keeps int(2.4) = 2


@pytest.mark.parametrize(
    "pixel, mode, want",
    [
        # test mode: a 2 x 2 canvas [x - 1, x + 1), the pixel is canvas (1, 1) -> the last
        # 16 x 16 block of the 32 x 32 crop (nearest: j samples floor(j / 16))
        ((60, 50), "test", 16 * 16),
        ((0, 0), "test", 16 * 16),  # canvas row / column 0 lies outside the image (zeros)
        ((119, 127), "test", 16 * 16),
        # train mode: the clipped window; inside the image 2 x 2 (one block), at the corner
        # (0, 0) it is the pixel alone, resized to the whole crop
        ((60, 50), "train", 16 * 16),
        ((0, 0), "train", 32 * 32),
    ],
)
def test_a_query_with_one_object_pixel_is_built(pixel, mode, want):
    ref, query = _pair_views(np.random.default_rng(13))
    one = np.zeros_like(query.mask)
    one[pixel] = True
    single = View(query.rgb, query.depth, one, query.K, query.pose)
    settings = RecordSettings(
        crop_size=32, crop_ratio=1.5, crop_mode=mode, roc_rule="clip", min_query_pixels=1
    )
    record = make_pair_record(ref, single, ObjectInfo(1, 0.1), settings)
    assert int(record["query_mask"].sum()) == want
    row, col = np.argwhere(record["query_mask"])[-1]  # the crop samples that one pixel
    np.testing.assert_allclose(record["query_rgb"][row, col], query.rgb[pixel] / 255.0)


def test_the_protocols_build_a_one_pixel_query():
    from o2a_jax.eval.protocols import get_protocol

    ref, query = _pair_views(np.random.default_rng(14))
    one = np.zeros_like(query.mask)
    one[61, 70] = True
    single = View(query.rgb, query.depth, one, query.K, query.pose)
    for name in ("linemod", "ycbv", "real275"):
        record = make_pair_record(
            ref, single, ObjectInfo(1, 0.1), get_protocol(name).record_settings(crop_size=32)
        )
        # one object pixel in a 2 x 2 window (ratio 1.2 or 1.5): a 16 x 16 block of the
        # 32 x 32 crop, as `test_a_query_with_one_object_pixel_is_built` derives
        assert int(record["query_mask"].sum()) == 16 * 16, name


class _OnePixelSource:
    """An evaluation source of two pairs: query 0 shows one object pixel, query 1 the whole
    mask (both cut with the LINEMOD protocol's settings)."""

    def __init__(self) -> None:
        from o2a_jax.eval.protocols import get_protocol

        ref, query = _pair_views(np.random.default_rng(15))
        one = np.zeros_like(query.mask)
        one[61, 70] = True
        settings = get_protocol("linemod").record_settings(crop_size=32)
        self.pairs = [
            make_pair_record(ref, q, ObjectInfo(1, 0.1), settings)
            for q in (View(query.rgb, query.depth, one, query.K, query.pose), query)
        ]

    def __len__(self) -> int:
        return 2

    def meta(self, index: int):
        from o2a_jax.eval.runner import PairMeta

        return PairMeta(im_id=index, obj_id=1)

    def __getitem__(self, index: int):
        from o2a_jax.eval.runner import EvalPair

        return EvalPair(self.meta(index), self.pairs[index])


def test_a_one_pixel_query_reaches_the_runner_and_is_a_solver_failed_row():
    """The README: a query needs one object pixel, then it is scored or failed by the solver.
    One pixel (a 16 x 16 block of identical points in the crop) gives the solver no pose:
    the runner keeps the pair and scoring makes it a `solver_failed` row; the full query next
    to it is solved and scored."""
    from o2a_jax.eval.failures import SOLVER_FAILED
    from o2a_jax.eval.protocols import get_protocol
    from o2a_jax.eval.runner import run_pairs
    from o2a_jax.eval.scoring import ObjectModel, score_outcomes
    from o2a_jax.inference.predictors import oracle_predictor
    from o2a_jax.inference.session import InferenceSession

    session = InferenceSession.for_model(None, None, predictor=oracle_predictor, batch_size=2)
    run = run_pairs(_OnePixelSource(), session, progress=False)
    assert [o.index for o in run.outcomes] == [0, 1] and not run.skips  # nothing dropped
    assert run.outcomes[0].num_points == 16 * 16 and not run.outcomes[0].valid
    assert run.outcomes[1].valid
    points = np.random.default_rng(0).uniform(-0.05, 0.05, (50, 3))
    models = {1: ObjectModel(obj_id=1, points=points, diameter_m=0.1)}
    rows = score_outcomes(run.outcomes, models, get_protocol("linemod"))
    assert [r["scored"] for r in rows] == [False, True]
    assert rows[0]["failure"] == SOLVER_FAILED and rows[0]["add_01d_correct"] == 0
