"""The predict CLI's input files and arguments for the inference tests (DEPTH_SCALE: mm per
depth PNG unit)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

DEPTH_SCALE = 0.1  # mm per PNG unit, as YCB-V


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
