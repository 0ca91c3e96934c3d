"""Training augmentation of pair records: pure functions of the record and a numpy Generator.

The loader seeds the generator from (seed, epoch, source index), so an augmented batch is
reproducible and a resumed run sees the same augmentation. Every function returns a new record
(the input is not modified) that still satisfies the pair-record contract:

* `crop_jitter`: re-cuts a view's crop around a shifted centre with a scaled side (the
  "train" crop rule applied inside the crop, nearest neighbour), consistently for RGB, mask,
  points and ROC, and updates the crop intrinsics; skipped for a view if no object pixel would
  remain.
* `ref_mask_noise`: erodes or dilates the reference mask (the network's condition input) by
  1..k px; reference ROC and points are zeroed outside the new mask (dilated pixels carry ROC 0).
* `ref_depth_noise`: Gaussian noise (std, metres) on the reference depth along each pixel's ray;
  the reference ROC is recomputed with the unchanged scale S and clipped to [0, 1], so the query
  targets stay valid.
* `color_jitter`: brightness, contrast and saturation factors in [1 - x, 1 + x], per view.
The query mask, points and ROC (loss targets and solver input) are only touched by crop jitter.
"""

from __future__ import annotations

import cv2
import numpy as np

from o2a_jax.geometry.roc import points_to_roc

from .config import AugmentConfig
from .crop import window_from_box

Record = dict[str, np.ndarray]
_VIEW_MAPS = ("rgb", "mask", "points", "roc")


def color_jitter(rgb: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """(H, W, 3) float32 RGB in [0, 1] with random brightness, contrast and saturation."""
    out = rgb * rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)
    contrast = rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)
    out = (out - out.mean()) * contrast + out.mean()
    grey = out @ np.array([0.299, 0.587, 0.114])
    saturation = rng.uniform(1 - cfg.saturation, 1 + cfg.saturation)
    out = (out - grey[..., None]) * saturation + grey[..., None]
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def crop_jitter(record: Record, view: str, rng: np.random.Generator, cfg: AugmentConfig) -> Record:
    """Record with view `view` ("ref" or "query") re-cropped (see module doc)."""
    out_size = record[f"{view}_mask"].shape[0]
    side = out_size * (1.0 + rng.uniform(-cfg.crop_scale, cfg.crop_scale))
    cx = out_size / 2.0 + rng.uniform(-cfg.crop_shift, cfg.crop_shift) * out_size
    cy = out_size / 2.0 + rng.uniform(-cfg.crop_shift, cfg.crop_shift) * out_size
    window = window_from_box(
        int(cx), int(cy), int(side), (out_size, out_size), out_size=out_size, mode="train"
    )
    if not window.apply(record[f"{view}_mask"]).any():
        return record
    out = dict(record)
    for name in _VIEW_MAPS:
        out[f"{view}_{name}"] = window.apply(record[f"{view}_{name}"])
    out[f"{view}_K"] = window.intrinsics(record[f"{view}_K"]).astype(np.float32)
    return out


def ref_mask_noise(record: Record, rng: np.random.Generator, cfg: AugmentConfig) -> Record:
    """Record with the reference mask eroded or dilated by 1..ref_mask_noise_px pixels."""
    mask = record["ref_mask"]
    pixels = int(rng.integers(1, cfg.ref_mask_noise_px + 1))
    op = cv2.erode if rng.random() < 0.5 else cv2.dilate
    new = op(mask.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=pixels).astype(bool)
    if not new.any():
        return record
    out = dict(record)
    out["ref_mask"] = new
    out["ref_roc"] = np.where(new[..., None], record["ref_roc"], np.float32(0))
    out["ref_points"] = np.where(new[..., None], record["ref_points"], np.float32(0))
    return out


def ref_depth_noise(record: Record, rng: np.random.Generator, cfg: AugmentConfig) -> Record:
    """Record with noisy reference depth (along the ray) and the matching reference ROC."""
    mask = record["ref_mask"] & (record["ref_points"][..., 2] > 0)
    points = record["ref_points"].astype(np.float64)
    z = points[..., 2]
    noise = rng.normal(0.0, cfg.ref_depth_noise_std, size=z.shape)
    factor = np.where(mask, 1.0 + noise / np.where(mask, z, 1.0), 1.0)
    noisy = points * factor[..., None]
    roc = np.clip(points_to_roc(noisy, record["roc_scale"].astype(np.float64)), 0.0, 1.0)
    out = dict(record)
    out["ref_points"] = np.where(mask[..., None], noisy, 0.0).astype(np.float32)
    out["ref_roc"] = np.where(mask[..., None], roc, 0.0).astype(np.float32)
    return out


class Augmenter:
    """`augmenter(record, rng) -> record` applying the enabled augmentations of `cfg` in order:
    crop jitter (each view), reference mask noise, reference depth noise, colour jitter."""

    def __init__(self, cfg: AugmentConfig) -> None:
        if not isinstance(cfg, AugmentConfig):
            raise ValueError(f"cfg: expected an AugmentConfig, got {type(cfg).__name__}")
        self.cfg = cfg

    def __call__(self, record: Record, rng: np.random.Generator) -> Record:
        cfg = self.cfg
        for view in ("ref", "query"):
            if cfg.crop_jitter_prob and rng.random() < cfg.crop_jitter_prob:
                record = crop_jitter(record, view, rng, cfg)
        if cfg.ref_mask_noise_prob and rng.random() < cfg.ref_mask_noise_prob:
            record = ref_mask_noise(record, rng, cfg)
        if cfg.ref_depth_noise_std:
            record = ref_depth_noise(record, rng, cfg)
        if cfg.brightness or cfg.contrast or cfg.saturation:
            record = dict(record)
            for view in ("ref", "query"):
                record[f"{view}_rgb"] = color_jitter(record[f"{view}_rgb"], rng, cfg)
        return record
