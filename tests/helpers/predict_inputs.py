"""Inputs of the inference tests: the `views` fixture (a held-out synthetic reference and
queries), a random tiny-model `checkpoint` fixture, and the predict CLI's files and arguments."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from helpers.eval_helpers import small_experiment, write_random_checkpoint
from o2a_jax.data.synthetic.generator import SyntheticPairSource

DEPTH_SCALE = 0.1  # mm per PNG unit, as YCB-V


@pytest.fixture(scope="module")
def views():
    """Reference and two query views of one held-out synthetic object (+ GT poses)."""
    cfg = small_experiment(num_heldout_pairs=4)
    source = SyntheticPairSource(cfg.data.synthetic, "heldout")
    first = source.generate(0)
    return cfg, first.ref.view, first.query.view, source.generate(1)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, views):
    """A random tiny-model checkpoint of the `views` experiment."""
    cfg = views[0]
    return write_random_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny", cfg.model)


def write_files(tmp: Path, ref, query) -> dict[str, Path]:
    """The predict CLI's input files of a reference and a query view: {flag name: path}."""
    files = {
        "ref_rgb": tmp / "ref.png", "ref_depth": tmp / "ref_depth.png",
        "ref_mask": tmp / "ref_mask.png", "query_rgb": tmp / "query.jpg.png",
        "query_depth": tmp / "query_depth.npy", "query_mask": tmp / "query_mask.png",
        "K": tmp / "K.json", "ref_pose": tmp / "ref_pose.json",
        "query_pose": tmp / "query_pose.json",
    }  # fmt: skip
    cv2.imwrite(str(files["ref_rgb"]), ref.rgb[:, :, ::-1])
    cv2.imwrite(str(files["query_rgb"]), query.rgb[:, :, ::-1])
    png = np.round(ref.depth * 1000.0 / DEPTH_SCALE).astype(np.uint16)
    cv2.imwrite(str(files["ref_depth"]), png)
    np.save(files["query_depth"], query.depth.astype(np.float32))
    cv2.imwrite(str(files["ref_mask"]), ref.mask.astype(np.uint8) * 255)
    cv2.imwrite(str(files["query_mask"]), query.mask.astype(np.uint8) * 255)
    files["K"].write_text(json.dumps({"cam_K": np.asarray(ref.K).reshape(-1).tolist()}))
    files["ref_pose"].write_text(json.dumps(np.asarray(ref.pose).tolist()))
    files["query_pose"].write_text(json.dumps(np.asarray(query.pose).tolist()))
    return files


def predict_argv(files, out: Path, checkpoint: Path) -> list[str]:
    """The predict CLI's arguments for `files` (write_files), crop 64."""
    argv = [
        "--checkpoint",
        str(checkpoint),
        "--crop-size",
        "64",
        "--out",
        str(out),
        "--depth-scale",
        str(DEPTH_SCALE),
    ]
    for key, path in files.items():
        argv += ["--" + key.replace("_", "-"), str(path)]
    return argv
