"""Does it learn? Train from scratch on synthetic pairs for a time or step budget, then evaluate.

Training: `python train.py`'s library on the chosen config (default `configs/learn`: its
docstring gives the model, the from-scratch settings and the pairs) with a constant learning
rate (after `--warmup` linear warm-up steps) for `--minutes` of training after the first
compile, or for exactly `--steps` steps (no time limit: use it to compare settings on a machine
whose speed varies). Evaluation: held-out synthetic objects (split "heldout", disjoint from the
training objects); the predicted query ROC is turned back into reference-camera points
(`roc_to_points`) and matched to the query point map with RANSAC-Umeyama
(o2a_jax.geometry.ransac); the scored pose is `T_rel_hat T_ref` (docs/evaluation.md §1.3). Metrics:
ADD(S)-0.1d recall, 5 deg 5 cm accuracy, mean rotation and translation error, and the held-out
symmetry-aware ROC loss (o2a_jax.train.losses.roc_loss), for three rows: the model; the model given
another pair's reference ("shuffled ref": each pair's reference RGB/ROC/mask is the next pair's
in its evaluation batch, everything else stays the pair's own), which shows whether the model
uses the reference at all; and the trivial baseline (identity relative rotation + centroid
translation).

Measured with the defaults (`python benchmarks/learn_synthetic.py`: configs/learn, batch 8,
lr 1e-3, 20 minutes = 3165 steps after a 100 s compile, 2-core AMD EPYC CPU, 128 held-out pairs):
                      ADD(S)-0.1d  5deg5cm  rot err deg  trans cm  ROC loss
  model                     0.680    0.188         14.5      1.03    0.0219
  model, shuffled ref       0.039    0.008         46.4      3.00    0.0722
  baseline                  0.398    0.094         32.0      0.40
The training loss fell from 0.055 (first tenth) to 0.030 (last tenth) and was still falling.
At a constant learning rate the end point varies: a `--steps 3000` run of the same config gave
ADD(S)-0.1d 0.430, 5deg5cm 0.102, 14.8 deg, 1.53 cm (still above the baseline on all three).
What did not learn in the same budget (the model's map stays the query-independent mean map,
at or above the baseline's rotation error): views up to 60 deg apart with +-30 deg roll
(cluttered scenes, `tiny`, 3200 steps: 48.5 vs 45.1 deg) and views up to 30 deg apart with
+-60 deg roll (clean scenes, configs/learn, 3000 steps: 53.2 vs 50.2 deg). With the relative
rotation set to none (same view, no roll) the same model reaches a loss of 0.02 in 600 steps,
so the network reads the query geometry quickly; learning to take a large relative rotation
from one reference is what needs the longer runs of the real recipe.

usage: python benchmarks/learn_synthetic.py [--minutes 20 | --steps N] [--config configs/learn]
         [--eval-pairs 128] [--lr 1e-3] [--warmup 0] [--workdir DIR] [--quick]
         [--set KEY=VALUE ...]
Prints a table, the machine, then one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import common  # noqa: E402

from o2a_jax import host_memory  # noqa: E402
from o2a_jax.config import add_override_flag, apply_overrides  # noqa: E402
from o2a_jax.data.record import stack_records  # noqa: E402
from o2a_jax.data.source_factory import open_source  # noqa: E402
from o2a_jax.experiment import load_experiment  # noqa: E402
from o2a_jax.geometry.ransac import batched_ransac_umeyama  # noqa: E402
from o2a_jax.geometry.roc import roc_to_points  # noqa: E402
from o2a_jax.metrics.add import add_or_adds_error, symmetric_from_count  # noqa: E402
from o2a_jax.metrics.degree_cm import rotation_translation_errors  # noqa: E402
from o2a_jax.models.inputs import model_inputs  # noqa: E402
from o2a_jax.train.loop import train  # noqa: E402
from o2a_jax.train.losses import roc_loss  # noqa: E402
from o2a_jax.train.state import build_model  # noqa: E402

MODEL_POINTS = 500
REFERENCE_INPUTS = ("ref_rgb", "ref_roc", "ref_mask")
LR = 1e-3
WARMUP_STEPS = 0


def centroid_baseline(batch: dict) -> np.ndarray:
    """(B, 4, 4) relative poses: identity rotation, translation = query - reference centroid."""
    out = np.tile(np.eye(4), (batch["query_mask"].shape[0], 1, 1))
    for i in range(out.shape[0]):
        q = batch["query_points"][i][batch["query_mask"][i]]
        r = batch["ref_points"][i][batch["ref_mask"][i]]
        out[i, :3, 3] = q.mean(0) - r.mean(0)
    return out


def shuffle_reference(batch: dict) -> dict:
    """The batch with every pair's reference (RGB, ROC, mask) taken from the next pair.

    Only the model input changes: the scoring fields (ROC scale, poses, query points) stay the
    pair's own, so the model is scored on its query with another object's reference.
    """
    return {k: np.roll(v, 1, axis=0) if k in REFERENCE_INPUTS else v for k, v in batch.items()}


def predict_relative(
    model, variables, batch: dict, key, *, model_batch: dict | None = None
) -> tuple[np.ndarray, float]:
    """Relative poses (B, 4, 4) from the model's ROC + RANSAC-Umeyama, and the ROC loss.

    `model_batch` (default `batch`) supplies the model inputs; the ROC scale, query points and
    loss targets always come from `batch`. Returns (poses ref cam -> query cam, float64;
    the batch's symmetry-aware smooth-L1 ROC loss of the clipped prediction).
    """
    jb = {k: jnp.asarray(v) for k, v in batch.items()}
    inputs = model_inputs(
        jb if model_batch is None else {k: jnp.asarray(v) for k, v in model_batch.items()}
    )
    out = _forward(model)(variables, *inputs)
    loss = float(roc_loss(out["pred_nocs"], jb))
    b, h, w, _ = out["pred_nocs"].shape
    src = roc_to_points(out["pred_nocs"], jb["roc_scale"]).reshape(b, h * w, 3)
    tgt = jb["query_points"].reshape(b, h * w, 3)
    valid = jb["query_mask"].reshape(b, h * w)
    fit = batched_ransac_umeyama(key, src, tgt, valid)
    return np.asarray(fit.pose, np.float64), loss


_FORWARDS: dict = {}


def _forward(model):
    """One jitted eval-mode forward per model (compiled once for every evaluation batch)."""
    if id(model) not in _FORWARDS:
        _FORWARDS[id(model)] = jax.jit(lambda v, q, r: model.apply(v, q, r, train=False))
    return _FORWARDS[id(model)]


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


def evaluate(model, variables, heldout, eval_pairs: int, batch_size: int) -> dict:
    """Score the model (true and shuffled references) and the baseline on held-out pairs.

    Returns {row: metrics} for rows "model", "model, shuffled ref" and "baseline"; model rows
    also carry "roc_loss", the mean held-out ROC loss over the evaluation batches.
    """
    parts: dict[str, list] = {"model": [], "model, shuffled ref": [], "baseline": []}
    losses: dict[str, list] = {"model": [], "model, shuffled ref": []}
    key = jax.random.PRNGKey(0)
    for start in range(0, eval_pairs, batch_size):
        batch = stack_records(
            [heldout[i] for i in range(start, min(start + batch_size, eval_pairs))]
        )
        k = jax.random.fold_in(key, start)
        for name, inputs in (("model", batch), ("model, shuffled ref", shuffle_reference(batch))):
            rel, loss = predict_relative(model, variables, batch, k, model_batch=inputs)
            parts[name].append((rel, batch))
            losses[name].append(loss)
        parts["baseline"].append((centroid_baseline(batch), batch))
    results = {}
    for name, rows in parts.items():
        rel = np.concatenate([r for r, _ in rows])
        batch = {k: np.concatenate([b[k] for _, b in rows]) for k in rows[0][1]}
        results[name] = score(rel, batch, heldout)
        if name in losses:
            results[name]["roc_loss"] = float(np.mean(losses[name]))
    return results


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--minutes", type=float, default=20.0, help="training budget after compile")
    budget.add_argument("--steps", type=int, default=None, help="step budget (no time limit)")
    p.add_argument("--config", default="configs/learn", help="config module (as train.py --config)")
    p.add_argument("--eval-pairs", type=int, default=128, help="held-out pairs evaluated")
    p.add_argument("--lr", type=float, default=LR, help="peak (constant) learning rate")
    p.add_argument("--warmup", type=int, default=WARMUP_STEPS, help="linear warm-up steps")
    p.add_argument("--workdir", default=None, help="run directory (default: a temp dir)")
    p.add_argument("--quick", action="store_true", help="1 minute, 16 evaluation pairs")
    add_override_flag(p)
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", force=True)
    logging.getLogger("absl").setLevel(logging.WARNING)
    minutes = 1.0 if args.quick else args.minutes
    steps = None if args.quick else args.steps
    eval_pairs = 16 if args.quick else args.eval_pairs
    budget = (
        [f"train.steps={steps}", "train.max_train_seconds=0"]
        if steps
        else [
            "train.steps=1000000",
            f"train.max_train_seconds={60 * minutes}",
        ]
    )

    _, cfg = load_experiment(args.config)
    cfg = apply_overrides(
        cfg,
        [
            *budget,
            "train.schedule=constant",
            f"train.warmup_steps={args.warmup}",
            f"train.max_lr={args.lr}",
            f"train.min_lr={args.lr}",
            "train.log_every=20",
            "train.checkpoint_every=1000000",
        ]
        + args.overrides,
    )
    workdir = args.workdir or tempfile.mkdtemp(prefix="o2a_learn_")
    t0 = time.perf_counter()
    summary = train(cfg, workdir)
    train_s = time.perf_counter() - t0
    state = summary["state"]

    heldout = open_source(dataclasses.replace(cfg.data, split="heldout"))
    results = evaluate(
        build_model(cfg),
        {"params": state.params, "batch_stats": state.batch_stats},
        heldout,
        eval_pairs,
        cfg.train.global_batch_size,
    )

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
    settings = args.overrides
    print(
        f"data: {syn.num_objects} objects, crop {cfg.data.crop_size}, views "
        f"{syn.view_angle_min_deg:g}-{syn.view_angle_max_deg:g} deg apart, roll +-"
        f"{syn.inplane_max_deg:g} deg; lr {args.lr:g} ({args.warmup} warm-up steps), batch "
        f"{cfg.train.global_batch_size}; --set overrides: {settings}"
    )
    print(
        f"trained {summary['final_step']} steps ({summary.get('stopped_early', 'done')}), "
        f"{train_s:.0f} s incl. compile; mean logged loss over the first tenth "
        f"{loss_curve['first_tenth']:.4f}, last tenth {loss_curve['last_tenth']:.4f}"
    )
    print(f"held-out pairs: {eval_pairs}")
    print(
        f"{'':20s} {'ADD(S)-0.1d':>11s} {'5deg5cm':>8s} {'rot err deg':>11s} {'trans cm':>8s} "
        f"{'ROC loss':>8s}"
    )
    for name, r in results.items():
        loss = f"{r['roc_loss']:8.4f}" if "roc_loss" in r else f"{'':8s}"
        print(
            f"{name:20s} {r['adds_0.1d']:11.3f} {r['5deg5cm']:8.3f} {r['mean_rot_deg']:11.1f} "
            f"{r['mean_trans_cm']:8.2f} {loss}"
        )
    machine = common.machine(host_memory=host_memory.describe())
    print("machine:", machine)
    print(
        json.dumps(
            {
                "benchmark": "learn_synthetic",
                "config": args.config,
                "minutes": None if steps else minutes,
                "step_budget": steps,
                "steps": summary["final_step"],
                "train_seconds": train_s,
                "eval_pairs": eval_pairs,
                "lr": args.lr,
                "warmup_steps": args.warmup,
                "final_loss": summary["last_metrics"].get("loss"),
                "settings": settings,
                "loss_curve": loss_curve,
                "machine": machine,
                "model": results["model"],
                "model_shuffled_ref": results["model, shuffled ref"],
                "baseline": results["baseline"],
            }
        )
    )
    return 0


if __name__ == "__main__":
    common.run_cpu_benchmark(main)
