"""Training augmentation: deterministic in its generator, contract-preserving, consistent."""

import numpy as np
from helpers.records import CROP, NSYM, real_record

from o2a_jax.data.augment import Augmenter, crop_jitter, ref_depth_noise, ref_mask_noise
from o2a_jax.data.config import AugmentConfig
from o2a_jax.data.record import PAIR_FIELDS, validate_pair_record

ALL = AugmentConfig(
    enabled=True,
    crop_jitter_prob=1.0,
    ref_mask_noise_prob=1.0,
    ref_depth_noise_std=0.002,
)


def test_augmentation_is_a_pure_function_of_the_generator():
    record = real_record(1)
    before = {k: v.copy() for k, v in record.items()}
    aug = Augmenter(ALL)
    a = aug(record, np.random.default_rng([0, 1, 2]))
    b = aug(record, np.random.default_rng([0, 1, 2]))
    c = aug(record, np.random.default_rng([0, 1, 3]))
    validate_pair_record(a, crop_size=CROP, max_symmetries=NSYM)
    for name in PAIR_FIELDS:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
        np.testing.assert_array_equal(record[name], before[name], err_msg=name)  # input intact
    assert not np.array_equal(a["query_rgb"], c["query_rgb"])


def test_ref_depth_noise_keeps_roc_consistent_with_points_and_scale():
    record = real_record(2)
    out = ref_depth_noise(
        record, np.random.default_rng(0), AugmentConfig(ref_depth_noise_std=0.003)
    )
    mask = out["ref_mask"]
    S = out["roc_scale"].astype(np.float64)
    p = out["ref_points"][mask].astype(np.float64)
    want = np.clip(p @ S[:3, :3].T + S[:3, 3] + 0.5, 0, 1)
    np.testing.assert_allclose(out["ref_roc"][mask], want, atol=1e-6)
    # the noise moves points along their rays: direction unchanged
    old = record["ref_points"][mask].astype(np.float64)
    np.testing.assert_allclose(p / p[:, 2:], old / old[:, 2:], atol=1e-6)
    assert 0.0005 < np.abs(p[:, 2] - old[:, 2]).std() < 0.006


def test_ref_mask_noise_zeroes_roc_and_points_off_the_new_mask():
    record = real_record(3)
    out = ref_mask_noise(record, np.random.default_rng(5), AugmentConfig(ref_mask_noise_px=2))
    assert out["ref_mask"].sum() != record["ref_mask"].sum()
    assert not out["ref_roc"][~out["ref_mask"]].any()
    assert not out["ref_points"][~out["ref_mask"]].any()


def _window(lo_hi_side, centre):
    half = int(lo_hi_side) // 2
    lo, hi = max(int(centre) - half, 0), min(int(centre) + half, CROP)
    return lo, hi, lo + np.floor(np.arange(CROP) * (hi - lo) / CROP).astype(int)


def test_crop_jitter_resamples_maps_and_intrinsics_consistently():
    record = real_record(4)
    cfg = AugmentConfig(crop_shift=0.1, crop_scale=0.4)
    out = crop_jitter(record, "query", np.random.default_rng(1), cfg)
    draws = np.random.default_rng(1)  # the same draws, in crop_jitter's order
    side = CROP * (1 + draws.uniform(-0.4, 0.4))
    cx = CROP / 2 + draws.uniform(-0.1, 0.1) * CROP
    cy = CROP / 2 + draws.uniform(-0.1, 0.1) * CROP
    x_lo, x_hi, cols = _window(side, cx)
    y_lo, y_hi, rows = _window(side, cy)
    for name in ("query_mask", "query_points", "query_roc", "query_rgb"):
        np.testing.assert_array_equal(out[name], record[name][rows[:, None], cols[None, :]])
    K = record["query_K"].astype(np.float64)
    sx, sy = CROP / (x_hi - x_lo), CROP / (y_hi - y_lo)
    want_K = [[K[0, 0] * sx, 0, (K[0, 2] - x_lo) * sx], [0, K[1, 1] * sy, (K[1, 2] - y_lo) * sy]]
    np.testing.assert_allclose(out["query_K"][:2], want_K, rtol=1e-6)
    for name in ("ref_mask", "ref_K", "ref_rgb"):
        np.testing.assert_array_equal(out[name], record[name])
