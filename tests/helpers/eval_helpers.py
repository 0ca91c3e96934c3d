"""Shared pieces of the evaluation / inference tests: a small experiment config, a tiny-model
checkpoint without compiling an init, a dataset folder evaluated end to end (and the Real275 test
folder), the oracle-predicted pose outputs of a batch."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from configs.tiny import get_config as tiny_config
from helpers.dataset_folders import write_real275
from o2a_jax.config import to_dict
from o2a_jax.convert.checkpoint import save_converted
from o2a_jax.eval import reports
from o2a_jax.eval.pipeline import EvalRequest, evaluate
from o2a_jax.eval.sources import DatasetOptions
from o2a_jax.experiment import ExperimentConfig
from o2a_jax.inference.predictors import oracle_predictor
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


def evaluate_folder(dataset, root, out, *, predictor=oracle_predictor, options=None):
    """(summary, results.json) of protocol `dataset` evaluated on the folder `root` into `out`
    (default: the GT-ROC oracle, batches of 2, no overlays)."""
    request = EvalRequest(
        dataset=dataset, data_root=str(root), workdir=str(out), batch_size=2, progress=False,
        num_overlays=0, dataset_options=options or DatasetOptions(),
    )  # fmt: skip
    summary = evaluate(request, predictor=predictor)
    return summary, json.loads((Path(out) / reports.RESULTS_JSON).read_text())


REAL275_INFO = {"bottle_a": {"diameter": 200.0}, "mug_b": {"diameter": 120.0}}
"""models_info.json of the Real275 test folder (mm, keyed by model name as Oryon's file)."""


def real275_folder(tmp_path: Path, info: bool = True) -> Path:
    """The Real275 test folder (test_readers.write_real275) under `tmp_path`, with
    REAL275_INFO as its models_info.json unless `info` is False."""
    root, _ = write_real275(tmp_path / "real275")
    if info:
        (root / "obj_models" / "real_test" / "models_info.json").write_text(
            json.dumps(REAL275_INFO)
        )
    return root


def reference_pose_outputs(batch) -> dict[str, np.ndarray]:
    """A stand-in pose step's outputs for `batch`: the GT ROC, identity relative pose (so the
    reference pose), every query valid with 100 points and inlier ratio 1."""
    b = batch["ref_pose"].shape[0]
    return {
        "pred_roc": batch["query_roc"],
        "pred_rel_pose": np.broadcast_to(np.eye(4), (b, 4, 4)),
        "pred_pose": batch["ref_pose"],
        "inlier_ratio": np.ones(b),
        "num_points": np.full(b, 100),
        "valid": np.ones(b, bool),
    }
