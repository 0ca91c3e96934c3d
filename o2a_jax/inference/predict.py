"""`python -m o2a_jax.inference.predict`: an object's pose in a query image from one reference.

    python -m o2a_jax.inference.predict --checkpoint workdir/tiny \
        --ref-rgb ref.png --ref-depth ref_depth.png --ref-mask ref_mask.png \
        --query-rgb q.png --query-depth q_depth.npy --query-mask q_mask.png \
        --K K.json [--query-K Kq.json] [--depth-scale 1.0] [--ref-pose T_ref.json] \
        [--query-pose T_q_gt.json] [--export-ply DIR] --out out/

Files: RGB PNG/JPG; depth as a 16-bit PNG (metres = value x depth_scale / 1000, the BOP
convention: depth_scale = mm per unit) or a .npy array in metres; mask PNG (non-zero = object);
K as JSON (a 3x3 list, {"K": 3x3}, {"cam_K": 9 numbers} or {"fx", "fy", "cx", "cy"}) or the
--fx/--fy/--cx/--cy flags; poses as JSON 4x4 lists (metres, object -> camera).

Writes `pose.json` (rel_pose reference camera -> query camera, pose when --ref-pose is given,
confidence, valid) and `pose.png` (the query with the predicted pose in green and, with
--query-pose, the GT in pink, as axes and a 3-D box; the predicted ROC map beside the reference's).
With --export-ply DIR also the predicted ROC points of the query's object pixels as PLY point
clouds coloured by the query crop (`point_cloud_export`): `pred_roc.ply` in the ROC cube and
`pred_points_ref_camera.ply` in the reference camera frame (metres).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from o2a_jax.checkpoint import CheckpointError
from o2a_jax.command import EXIT_OK, bad_input, run_main, setup_logging

from . import drawing
from .estimator import Frame, PoseEstimator, PoseResult, object_box_points
from .point_cloud_export import export_roc_clouds

DEFAULT_CHECKPOINT = "workdir/tiny"


def _existing(path: str, flag: str) -> Path:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{flag}: file {p} does not exist")
    return p


def read_rgb(path: str, flag: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a PNG / JPG."""
    image = cv2.imread(str(_existing(path, flag)), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"{flag}: {path} is not a readable image")
    return np.ascontiguousarray(image[:, :, ::-1])


def read_depth(path: str, flag: str, depth_scale: float) -> np.ndarray:
    """(H, W) float32 metres from a .npy (metres) or a 16-bit PNG (value x depth_scale mm)."""
    p = _existing(path, flag)
    if p.suffix == ".npy":
        depth = np.load(p)
        if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.number):
            raise ValueError(f"{flag}: {p} must hold an (H, W) array in metres, got {depth.shape}")
        return np.asarray(depth, np.float32)
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2:
        raise ValueError(f"{flag}: {p} is not a single-channel depth PNG")
    if raw.dtype != np.uint16:
        raise ValueError(f"{flag}: {p} is {raw.dtype}; expected a 16-bit PNG (or a .npy in m)")
    if not depth_scale > 0:
        raise ValueError(f"--depth-scale: expected > 0 (mm per PNG unit), got {depth_scale}")
    return (raw.astype(np.float64) * depth_scale / 1000.0).astype(np.float32)


def read_mask(path: str, flag: str) -> np.ndarray:
    """(H, W) bool: non-zero pixels of a mask PNG (first channel of a colour PNG)."""
    raw = cv2.imread(str(_existing(path, flag)), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"{flag}: {path} is not a readable image")
    return (raw if raw.ndim == 2 else raw[:, :, 0]) > 0


def read_K(path: str | None, flag: str, fx=None, fy=None, cx=None, cy=None) -> np.ndarray:
    """(3, 3) intrinsics from a JSON file or from fx, fy, cx, cy."""
    if path is None:
        if None in (fx, fy, cx, cy):
            raise ValueError(f"{flag}: give a K JSON file or all of --fx --fy --cx --cy")
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    data = json.loads(_existing(path, flag).read_text())
    if isinstance(data, dict):
        if {"fx", "fy", "cx", "cy"} <= set(data):
            return read_K(None, flag, data["fx"], data["fy"], data["cx"], data["cy"])
        data = data.get("K", data.get("cam_K"))
    K = np.asarray(data, np.float64)
    if K.size != 9:
        raise ValueError(f"{flag}: {path} must hold a 3x3 K, 9 numbers or fx/fy/cx/cy")
    return K.reshape(3, 3)


def read_pose(path: str | None, flag: str) -> np.ndarray | None:
    """(4, 4) pose (metres) from a JSON list (or {"pose": ...}), None without a path."""
    if path is None:
        return None
    data = json.loads(_existing(path, flag).read_text())
    pose = np.asarray(data["pose"] if isinstance(data, dict) else data, np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"{flag}: {path} must hold a 4x4 matrix, got shape {pose.shape}")
    return pose


def picture(query: Frame, result: PoseResult, corners, ref_pose, query_pose) -> np.ndarray:
    """Query with the predicted (and GT) pose, beside the predicted and reference ROC maps.

    Images under 256 pixels high are upscaled (nearest) so the drawing stays legible.
    """
    T_ref = np.eye(4) if ref_pose is None else ref_pose
    pred = result.rel_pose @ T_ref
    factor = max(1, -(-256 // int(np.asarray(query.rgb).shape[0])))
    image, K = drawing.upscale(query.rgb, factor, query.K)
    label = "" if result.valid else "INVALID (solver failed)"
    overlay = drawing.pose_overlay(image, K, corners, pred, query_pose, label=label)
    side = max(192, overlay.shape[0] // 2)

    def roc(values, mask):
        return cv2.resize(
            drawing.roc_image(values, mask), (side, side), interpolation=cv2.INTER_NEAREST
        )

    caption = "pred green" + (" / GT pink" if query_pose is not None else "")
    return drawing.hstack(
        [
            drawing.labelled(overlay, caption),
            drawing.labelled(roc(result.roc, result.roc_mask), "predicted ROC"),
            drawing.labelled(roc(result.ref_roc, result.ref_mask), "reference ROC"),
        ]
    )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m o2a_jax.inference.predict",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--checkpoint",
        default=DEFAULT_CHECKPOINT,
        help="train.py work directory (latest step) or converted checkpoint",
    )
    for who in ("ref", "query"):
        p.add_argument(f"--{who}-rgb", required=True)
        p.add_argument(f"--{who}-depth", required=True, help="16-bit PNG or .npy (metres)")
        p.add_argument(f"--{who}-mask", required=True)
    p.add_argument("--K", help="reference intrinsics JSON (also the query's by default)")
    p.add_argument("--query-K", help="query intrinsics JSON (default: --K)")
    for name in ("fx", "fy", "cx", "cy"):
        p.add_argument(f"--{name}", type=float)
    p.add_argument("--depth-scale", type=float, default=1.0, help="mm per depth PNG unit")
    p.add_argument("--ref-pose", help="JSON 4x4 object -> reference camera pose (metres)")
    p.add_argument("--query-pose", help="JSON 4x4 GT object -> query camera pose, drawn in pink")
    p.add_argument("--crop-ratio", type=float, help="crop enlargement (default: training's)")
    p.add_argument(
        "--crop-size",
        type=int,
        help="model input side (default: training's, 192 for converted weights)",
    )
    p.add_argument("--out", default="predict_out", help="output folder")
    p.add_argument(
        "--export-ply",
        metavar="DIR",
        help="also write the predicted ROC points as PLY clouds (ROC cube, reference camera)",
    )
    p.add_argument("--ply-ascii", action="store_true", help="ASCII PLY (default: binary)")
    return p


def run(argv: list[str] | None = None) -> dict:
    """Parse `argv`, estimate, write pose.json and pose.png; returns the pose JSON dict."""
    args = build_parser().parse_args(argv)
    K = read_K(args.K, "--K", args.fx, args.fy, args.cx, args.cy)
    K_query = read_K(args.query_K, "--query-K") if args.query_K else K
    scale = args.depth_scale
    reference = Frame(
        read_rgb(args.ref_rgb, "--ref-rgb"),
        read_depth(args.ref_depth, "--ref-depth", scale),
        read_mask(args.ref_mask, "--ref-mask"),
        K,
    )
    query = Frame(
        read_rgb(args.query_rgb, "--query-rgb"),
        read_depth(args.query_depth, "--query-depth", scale),
        read_mask(args.query_mask, "--query-mask"),
        K_query,
    )
    ref_pose = read_pose(args.ref_pose, "--ref-pose")
    query_pose = read_pose(args.query_pose, "--query-pose")
    overrides = {
        k: v
        for k, v in (("crop_ratio", args.crop_ratio), ("crop_size", args.crop_size))
        if v is not None
    }
    estimator = PoseEstimator.from_checkpoint(args.checkpoint, **overrides)
    [result] = estimator.estimate(
        reference,
        query,
        ref_pose=ref_pose,
        query_poses=None if query_pose is None else [query_pose],
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    doc = {
        "rel_pose": result.rel_pose.tolist(),
        "pose": None if result.pose is None else result.pose.tolist(),
        "confidence": result.confidence,
        "valid": result.valid,
        "num_points": result.num_points,
        "checkpoint": str(args.checkpoint),
        "frames": "rel_pose: reference camera -> query camera; pose: object -> query camera (m)",
    }
    if args.export_ply:
        doc["point_clouds"] = _export_clouds(args, result)
    (out / "pose.json").write_text(json.dumps(doc, indent=1) + "\n")
    points = object_box_points(reference, ref_pose)
    corners = drawing.box_corners(points.min(0), points.max(0))
    drawing.write_png(out / "pose.png", picture(query, result, corners, ref_pose, query_pose))
    return doc


def _export_clouds(args, result: PoseResult) -> dict:
    """PLY clouds of `result`'s predicted ROC map into --export-ply; {path: vertex count}."""
    counts = export_roc_clouds(
        args.export_ply, result.roc, result.roc_mask, result.query_rgb, result.roc_scale,
        binary=not args.ply_ascii,
    )  # fmt: skip
    return {str(Path(args.export_ply) / name): n for name, n in counts.items()}


def main(argv: list[str] | None = None) -> int:
    setup_logging()
    try:
        doc = run(argv)
    except (FileNotFoundError, ValueError, CheckpointError) as err:
        return bad_input(err)
    print(json.dumps(doc, indent=1))
    return EXIT_OK


def entry_point() -> None:
    """`o2a-predict` / `python -m o2a_jax.inference.predict`."""
    run_main(main)


if __name__ == "__main__":
    entry_point()
