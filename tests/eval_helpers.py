"""Shared pieces of the evaluation / inference tests: a small experiment config, a tiny-model
checkpoint without compiling an init, float64 reference implementations of the metrics."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from configs.tiny import get_config as tiny_config
from o2a_jax.config import to_dict
from o2a_jax.convert.checkpoint import save_converted
from o2a_jax.experiment import ExperimentConfig
from o2a_jax.models.structure import host_init


def small_experiment(num_heldout_pairs: int = 6) -> ExperimentConfig:
    """configs/tiny (tiny model, 128-pixel frames, 64-pixel crops) with few held-out pairs."""
    cfg = tiny_config()
    synthetic = dataclasses.replace(
        cfg.data.synthetic, num_heldout_pairs=num_heldout_pairs, num_distractors=1
    )
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, synthetic=synthetic))


def write_config_json(path: Path, cfg: ExperimentConfig) -> Path:
    path.write_text(json.dumps(to_dict(cfg)))
    return path


def write_random_checkpoint(path: Path, model_config, seed: int = 0) -> Path:
    """A converted checkpoint (`save_converted`) of random tiny-model variables."""
    variables = host_init(model_config, seed=seed)
    if not variables["batch_stats"]:
        variables.pop("batch_stats")
    save_converted(path, variables, model_config)
    return path


# --------------------------------------------------------------- float64 reference metrics
def transform(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    pose = np.asarray(pose, np.float64)
    return points @ pose[:3, :3].T + pose[:3, 3]


def add_ref(pred, gt, points) -> float:
    return float(np.linalg.norm(transform(pred, points) - transform(gt, points), axis=1).mean())


def adds_ref(pred, gt, points) -> float:
    """For each GT-posed point the nearest estimate-posed point (BOP adi)."""
    a, b = transform(gt, points), transform(pred, points)
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    return float(d.min(axis=1).mean())


def vocap_ref(errors, tau: float = 0.1) -> float:
    """Exact area of the VOCap step curve (k/n on (e_(k-1), e_(k)], m/n after e_(m)) / tau."""
    e = np.sort(np.asarray(errors, np.float64))
    n = e.size
    area, prev, m = 0.0, 0.0, 0
    for k, value in enumerate(e, start=1):
        if value >= tau:
            break
        area += k / n * (value - prev)
        prev, m = value, k
    return (area + m / n * (tau - prev)) / tau


def rotation_deg_ref(pred, gt) -> float:
    r = np.asarray(pred)[:3, :3] @ np.asarray(gt)[:3, :3].T
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))
