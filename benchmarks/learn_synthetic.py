"""Does it learn? Train from scratch on synthetic pairs for a wall-clock budget, then evaluate.

Training: `python train.py`'s library on the chosen config (default `tiny`) with a constant
learning rate for `--minutes` of training after the first compile. Evaluation: held-out synthetic
objects (split "heldout", disjoint from the training objects); the predicted query ROC is
turned back into reference-camera points (`roc_to_points`) and matched to the query point map
with RANSAC-Umeyama (o2a_jax.geometry.ransac); the scored pose is `T_rel_hat T_ref`
(EVALUATION 1.3). Metrics: ADD(S)-0.1d recall, 5 deg 5 cm accuracy and mean rotation error,
next to the trivial baseline (identity relative rotation + centroid translation).

From-scratch settings (`FROM_SCRATCH`, applied before `--set`): the official recipe fine-tunes
a pretrained SD-1.5 VAE + UNet (VAE frozen, UNet lr x 0.01); from random weights a frozen VAE
would leave the query only a random 4-channel latent at 1/8 scale and the UNet (which carries
the cross-attention to the reference) would barely move, so here both train at the full rate.
300 objects; views at most 60 deg apart with +-30 deg camera roll (the default 20-150 deg /
+-45 deg pairs are far harder than a 20-minute CPU budget can show).

usage: python benchmarks/learn_synthetic.py [--minutes 20] [--config tiny] [--eval-pairs 64]
         [--workdir DIR] [--quick] [--set KEY=VALUE ...]
Prints a table, the machine, then one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from o2a_jax import train_lib  # noqa: E402
from o2a_jax.config import apply_overrides  # noqa: E402
from o2a_jax.data.loader import open_source  # noqa: E402
from o2a_jax.data.record import stack_records  # noqa: E402
from o2a_jax.geometry.ransac import batched_ransac_umeyama  # noqa: E402
from o2a_jax.geometry.roc import roc_to_points  # noqa: E402
from o2a_jax.metrics.add import add_or_adds_error, symmetric_from_count  # noqa: E402
from o2a_jax.metrics.degree_cm import rotation_translation_errors  # noqa: E402
from o2a_jax.train_config import load_experiment  # noqa: E402

MODEL_POINTS = 500
FROM_SCRATCH = (
    "train.unet_lr_scale=1.0",
    "train.freeze_vae=false",
    "data.synthetic.num_objects=300",
    "data.synthetic.view_angle_min_deg=0",
    "data.synthetic.view_angle_max_deg=60",
    "data.synthetic.inplane_max_deg=30",
)


def centroid_baseline(batch: dict) -> np.ndarray:
    """(B, 4, 4) relative poses: identity rotation, translation = query - reference centroid."""
    out = np.tile(np.eye(4), (batch["query_mask"].shape[0], 1, 1))
    for i in range(out.shape[0]):
        q = batch["query_points"][i][batch["query_mask"][i]]
        r = batch["ref_points"][i][batch["ref_mask"][i]]
        out[i, :3, 3] = q.mean(0) - r.mean(0)
    return out


def predict_relative(model, variables, batch: dict, key) -> np.ndarray:
    """(B, 4, 4) relative poses from the model's ROC + RANSAC-Umeyama (ref cam -> query cam)."""
    jb = {k: jnp.asarray(v) for k, v in batch.items()}
    out = jax.jit(lambda v, q, r: model.apply(v, q, r, train=False))(
        variables, *train_lib.model_inputs(jb)
    )
    b, h, w, _ = out["pred_nocs"].shape
    src = roc_to_points(out["pred_nocs"], jb["roc_scale"]).reshape(b, h * w, 3)
    tgt = jb["query_points"].reshape(b, h * w, 3)
    valid = jb["query_mask"].reshape(b, h * w)
    fit = batched_ransac_umeyama(key, src, tgt, valid)
    return np.asarray(fit.pose, np.float64)


def score(rel: np.ndarray, batch: dict, source) -> dict:
    """ADD(S)-0.1d, 5deg5cm and mean rotation error of relative poses `rel` (B, 4, 4)."""
    est = rel @ batch["ref_pose"].astype(np.float64)
    gt = batch["query_pose"].astype(np.float64)
    add_ok = []
    for i in range(est.shape[0]):
        obj = int(batch["obj_id"][i])
        points = source.model_points(obj, MODEL_POINTS)
        sym = symmetric_from_count(int(batch["sym_count"][i]))
        err = add_or_adds_error(est[i], gt[i], points, symmetric=sym)
        add_ok.append(float(err) < 0.1 * float(batch["diameter"][i]))
    rot, trans_cm = rotation_translation_errors(est, gt)
    return {
        "adds_0.1d": float(np.mean(add_ok)),
        "5deg5cm": float(np.mean((rot < 5) & (trans_cm < 5))),
        "mean_rot_deg": float(np.mean(rot)),
        "mean_trans_cm": float(np.mean(trans_cm)),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=20.0, help="training budget after compile")
    p.add_argument("--config", default="tiny", help="config module (as train.py --config)")
    p.add_argument("--eval-pairs", type=int, default=64, help="held-out pairs evaluated")
    p.add_argument("--lr", type=float, default=1e-3, help="constant learning rate")
    p.add_argument("--workdir", default=None, help="run directory (default: a temp dir)")
    p.add_argument("--quick", action="store_true", help="1 minute, 16 evaluation pairs")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override, as train.py --set (repeatable)",
    )
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", force=True)
    logging.getLogger("absl").setLevel(logging.WARNING)
    minutes = 1.0 if args.quick else args.minutes
    eval_pairs = 16 if args.quick else args.eval_pairs

    _, cfg = load_experiment(args.config)
    cfg = apply_overrides(
        cfg,
        [
            "train.steps=1000000",
            "train.schedule=constant",
            "train.warmup_steps=0",
            f"train.max_lr={args.lr}",
            f"train.min_lr={args.lr}",
            "train.log_every=20",
            "train.checkpoint_every=1000000",
            f"train.max_train_seconds={60 * minutes}",
            *FROM_SCRATCH,
        ]
        + args.overrides,
    )
    workdir = args.workdir or tempfile.mkdtemp(prefix="o2a_learn_")
    t0 = time.perf_counter()
    summary = train_lib.train(cfg, workdir)
    train_s = time.perf_counter() - t0
    state = summary["state"]

    heldout = open_source(dataclasses.replace(cfg.data, split="heldout"))
    model = train_lib.build_model(cfg)
    variables = {"params": state.params, "batch_stats": state.batch_stats}
    rows = {"model": [], "baseline": []}
    batch_size = cfg.train.global_batch_size
    key = jax.random.PRNGKey(0)
    for start in range(0, eval_pairs, batch_size):
        idx = range(start, min(start + batch_size, eval_pairs))
        batch = stack_records([heldout[i] for i in idx])
        rows["model"].append(
            (predict_relative(model, variables, batch, jax.random.fold_in(key, start)), batch)
        )
        rows["baseline"].append((centroid_baseline(batch), batch))
    results = {}
    for name, parts in rows.items():
        rel = np.concatenate([r for r, _ in parts])
        batch = {k: np.concatenate([b[k] for _, b in parts]) for k in parts[0][1]}
        results[name] = score(rel, batch, heldout)

    logged = [
        json.loads(line)
        for line in (Path(workdir) / "metrics.jsonl").read_text().splitlines()
        if '"loss"' in line
    ]
    losses = [m["loss"] for m in logged]
    k = max(1, len(losses) // 10)
    loss_curve = {
        "first_tenth": float(np.mean(losses[:k])),
        "last_tenth": float(np.mean(losses[-k:])),
    }
    syn = cfg.data.synthetic
    print(
        f"data: {syn.num_objects} objects, crop {cfg.data.crop_size}, views "
        f"{syn.view_angle_min_deg:g}-{syn.view_angle_max_deg:g} deg apart, roll +-"
        f"{syn.inplane_max_deg:g} deg; unet_lr_scale {cfg.train.unet_lr_scale:g}, freeze_vae "
        f"{cfg.train.freeze_vae}; settings: {list(FROM_SCRATCH) + args.overrides}"
    )
    print(
        f"trained {summary['final_step']} steps ({summary.get('stopped_early', 'done')}), "
        f"{train_s:.0f} s incl. compile; mean logged loss over the first tenth "
        f"{loss_curve['first_tenth']:.4f}, last tenth {loss_curve['last_tenth']:.4f}"
    )
    print(f"{'':10s} {'ADD(S)-0.1d':>11s} {'5deg5cm':>8s} {'rot err deg':>11s} {'trans cm':>8s}")
    for name, r in results.items():
        print(
            f"{name:10s} {r['adds_0.1d']:11.3f} {r['5deg5cm']:8.3f} {r['mean_rot_deg']:11.1f} "
            f"{r['mean_trans_cm']:8.2f}"
        )
    machine = {
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "jax": jax.__version__,
        "device": str(jax.devices()[0]),
    }
    print("machine:", machine)
    print(
        json.dumps(
            {
                "benchmark": "learn_synthetic",
                "config": args.config,
                "minutes": minutes,
                "steps": summary["final_step"],
                "eval_pairs": eval_pairs,
                "final_loss": summary["last_metrics"].get("loss"),
                "settings": list(FROM_SCRATCH) + args.overrides,
                "loss_curve": loss_curve,
                "machine": machine,
                **results,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
