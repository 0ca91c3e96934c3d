"""Train-step parity: this project's step against the official step on the same weights and batch.

    python -m o2a_jax.compare --train-step --config CONFIG --weights STATE_DICT --batch B.npz \\
        [--steps 3] [--decay-steps 10] [--reference DIR] [--write-reference DIR]

CONFIG and STATE_DICT as for the forward comparison (o2a_jax.compare); B.npz is a batch under
the official loader's keys (o2a_jax.parity.batch_file). The official recipe's optimizer
(configs/sd15: AdamW lr 1e-4, wd 0.05, UNet x 0.01, poly 0.9 to 1e-6) runs with the decay
horizon `--decay-steps`; this project's step is train.setup's (`TrainSetup.gradient_step`) on a
one-device mesh, float32, BatchNorm in train mode.

The other side is the eager-torch port trained by `o2a_jax.parity.torch_train`, or, with
`--reference DIR`, figures saved by the official code: `train_step.json` ({"losses": [...],
"lrs": [...]}, optional "choices"), `grads_step1.npz`, `bn_after_step1.npz`,
`params_after_step1.npz`, `params_after_step3.npz`, every array under its official state-dict
key in torch layout; optionally "losses_float64" in the JSON, the same steps of the official
code run in float64, which sets the loss bound after step 1 (below). `--write-reference DIR`
saves the port's figures in that layout.

Prints per step the loss of both sides, the worst per-leaf gradient error and the parameter
error after the update, then one JSON line; exits 1 when a bound is exceeded (2 on input it
cannot read):
- loss: relative error <= 2e-6 at step 1; after it <= 3 x the float32 noise of the official
  step: AdamW turns float32 rounding in near-zero gradients into +-lr updates, so two float32
  runs part by that much from step 2 on. The noise is |f32 - f64| / |f64| of the reference's
  "losses_float64" where given, else 1.75e-5, the official code's own float32 against float64
  loss difference measured at step 2 (issue 26; the official step against this one differed by
  1.8e-5 and 1.3e-5 at steps 2 and 3). The chosen symmetry candidate per sample equal;
- gradients (step 1): per leaf max |g - g_ref| <= 1e-3 max |g_ref|, except leaves whose true
  gradient is zero (biases and embeddings feeding a norm that removes them: float32 noise,
  max |g_ref| <= 1e-6 x the largest leaf's), compared in absolute terms: <= 1e-6 x that largest;
- BatchNorm running statistics after step 1: max abs error <= 1e-6 (reported for later steps);
- parameters after each step: |p - p_ref| <= 0.1 x the group's max lr for 99.9 % of the values
  and <= 2 x for all (Adam's eps makes values whose gradients are ~1e-7 sensitive).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
from pathlib import Path
from typing import Any

import jax
import numpy as np

from o2a_jax.command import EXIT_MISMATCH, EXIT_OK, run_refusing_bad_input
from o2a_jax.convert.torch_layout import flax_to_torch_state_dict, torch_state_dict_to_flax
from o2a_jax.models.config import ModelConfig, load_model_config
from o2a_jax.models.inputs import model_inputs
from o2a_jax.models.one2any import One2Any
from o2a_jax.parity.torch_model import UNET
from o2a_jax.run_config import TrainConfig
from o2a_jax.train import sharding
from o2a_jax.train.losses import roc_loss_terms
from o2a_jax.train.setup import setup
from o2a_jax.train.state import place_state

EXIT_FAIL = EXIT_MISMATCH
LOSS_RTOL = 2e-6  # step 1: both sides start from the same weights
FLOAT32_STEP_NOISE = 1.75e-5  # official f32 vs f64 loss, step 2 (issue 26): the stated noise
NOISE_FACTOR = 3.0
GRAD_RTOL = 1e-3
ZERO_GRAD_FRACTION = 1e-6  # of the largest leaf's max |g|: below it a leaf's gradient is noise
BN_ATOL = 1e-6
PARAM_LR_FRACTION, PARAM_QUANTILE, PARAM_LR_MAX = 0.1, 0.999, 2.0
BN_SUFFIXES = (".running_mean", ".running_var")


def official_train_config(batch_size: int, decay_steps: int, steps: int) -> TrainConfig:
    """configs/sd15's optimizer and loss (the official recipe) with horizon `decay_steps`."""
    from configs.sd15 import get_config

    recipe = get_config().train
    return dataclasses.replace(
        recipe,
        epochs=0,
        keep_epochs=(),  # step-based here: no epochs to keep
        steps=max(steps, decay_steps),
        decay_steps=decay_steps,
        global_batch_size=batch_size,
        shard_optimizer_state=False,
    )


@functools.lru_cache(maxsize=4)
def jax_step_fns(config: ModelConfig, train_cfg: TrainConfig):
    """(TrainSetup, mesh, jitted step, jitted choices) for one config pair, the step from
    `train.setup` on a one-device mesh: cached, so repeated comparisons in one process compile
    once. The step returns (state, loss, grads, lr of the update)."""
    from configs.sd15 import get_config

    model = One2Any(config)
    mesh = sharding.make_mesh(jax.devices()[:1])
    experiment = dataclasses.replace(get_config(), model=config, train=train_cfg)
    built = setup(experiment, mesh, model=model)

    @jax.jit
    def step(state, batch, rng):
        new_state, metrics, grads = built.gradient_step(state, batch, rng)
        return new_state, metrics["loss"], grads, built.schedule(state.step)

    @jax.jit
    def choices(params, batch_stats, batch):
        out, _ = model.apply(
            {"params": params, "batch_stats": batch_stats}, *model_inputs(batch),
            train=True, mutable=["batch_stats"],
        )  # fmt: skip
        return roc_loss_terms(out["pred_nocs"], batch, beta=train_cfg.loss_beta)[2]

    return built, mesh, step, choices


def run_jax_steps(
    config: ModelConfig, state_dict: dict, pair_batch: dict, train_cfg: TrainConfig, steps: int
) -> list[dict]:
    """This project's step `steps` times on one device. Per step: loss, lr, choices, the
    gradients and the state after the update as official-key torch-layout arrays."""
    variables = torch_state_dict_to_flax(state_dict, config)
    built, mesh, step, choices = jax_step_fns(config, train_cfg)
    # Placed as the step returns it: with the default single-device placement the second call
    # would see new input shardings and compile again.
    state = place_state(variables, built.optimizer, built.shardings)
    batch = sharding.host_to_global(pair_batch, mesh)
    records = []
    for _ in range(steps):
        chosen = choices(state.params, state.batch_stats, batch)
        state, loss, grads, lr = step(state, batch, jax.random.key(0))
        stats = jax.device_get(state.batch_stats)
        grads_sd = flax_to_torch_state_dict(
            {"params": jax.device_get(grads), "batch_stats": stats}, config
        )
        after = flax_to_torch_state_dict(
            {"params": jax.device_get(state.params), "batch_stats": stats}, config
        )
        records.append(
            {
                "loss": float(loss),
                "lr": float(lr),
                "choices": [int(c) for c in np.asarray(chosen)],
                "grads": grads_sd,
                "state": after,
            }
        )
    return records


def run_torch_steps(
    config: ModelConfig, state_dict: dict, official_batch: dict, train_cfg: TrainConfig, steps: int
) -> list[dict]:
    """The official step on the eager-torch port, the same records as `run_jax_steps`."""
    import torch

    from o2a_jax.parity.torch_model import TorchOne2Any
    from o2a_jax.parity.torch_train import TorchTrainer

    torch.manual_seed(0)
    trainer = TorchTrainer(TorchOne2Any(config, state_dict), train_cfg, train_cfg.decay_steps)
    tensors = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in official_batch.items()}
    records = []
    for _ in range(steps):
        out = trainer.step(tensors)
        records.append({**out, "state": trainer.state_dict()})
    return records


def write_reference(records: list[dict], directory: Path) -> None:
    """The official-code reference layout (module docstring) from port or project records."""
    directory.mkdir(parents=True, exist_ok=True)
    summary = {
        "losses": [r["loss"] for r in records],
        "lrs": [r["lr"] for r in records],
        "choices": [r["choices"] for r in records],
    }
    (directory / "train_step.json").write_text(json.dumps(summary, indent=1))
    first = records[0]["state"]
    np.savez(directory / "grads_step1.npz", **records[0]["grads"])
    bn = {k: v for k, v in first.items() if k.endswith(BN_SUFFIXES)}
    np.savez(directory / "bn_after_step1.npz", **bn)
    for n in (1, 3):
        if len(records) >= n:
            np.savez(directory / f"params_after_step{n}.npz", **records[n - 1]["state"])


def read_reference(directory: Path, steps: int) -> list[dict]:
    """Records from an official-code reference folder: loss, lr and (where saved) choices per
    step; grads and the state at step 1, the state at step 3 when saved."""
    summary_path = directory / "train_step.json"
    if not summary_path.is_file():
        raise ValueError(f"--reference: {summary_path} not found")
    summary = json.loads(summary_path.read_text())
    for key in ("losses", "lrs") + (("losses_float64",) if "losses_float64" in summary else ()):
        if len(summary.get(key, [])) < steps:
            raise ValueError(f"{summary_path}: '{key}' has fewer than {steps} entries")
    records = []
    for i in range(steps):
        record = {"loss": summary["losses"][i], "lr": summary["lrs"][i]}
        if "losses_float64" in summary:
            record["loss_float64"] = summary["losses_float64"][i]
        if "choices" in summary:
            record["choices"] = summary["choices"][i]
        path = directory / f"params_after_step{i + 1}.npz"
        if path.is_file():
            record["state"] = dict(np.load(path))
        records.append(record)
    for name in ("grads_step1.npz", "bn_after_step1.npz", "params_after_step1.npz"):
        if not (directory / name).is_file():
            raise ValueError(f"--reference: {directory / name} not found")
    records[0]["grads"] = dict(np.load(directory / "grads_step1.npz"))
    records[0]["state"] = {**records[0]["state"], **dict(np.load(directory / "bn_after_step1.npz"))}
    return records


def loss_bound(step: int, noise_rel: float | None = None) -> float:
    """Relative loss bound of update `step` (1 for the first): LOSS_RTOL at step 1, after it
    NOISE_FACTOR x the float32 noise (`noise_rel`, measured, or FLOAT32_STEP_NOISE), never
    below LOSS_RTOL."""
    if step < 1:
        raise ValueError(f"step: expected >= 1, got {step}")
    if step == 1:
        return LOSS_RTOL
    noise = FLOAT32_STEP_NOISE if noise_rel is None else noise_rel
    return max(LOSS_RTOL, NOISE_FACTOR * noise)


def _float32_noise(record: dict) -> float | None:
    if "loss_float64" not in record:
        return None
    exact = record["loss_float64"]
    return abs(record["loss"] - exact) / max(abs(exact), 1e-30)


def _group_unit(key: str, train_cfg: TrainConfig) -> float:
    return train_cfg.max_lr * (train_cfg.unet_lr_scale if key.startswith(UNET) else 1.0)


def compare_records(ours: list[dict], ref: list[dict], train_cfg: TrainConfig) -> list[dict]:
    """Per step: loss / lr errors, choices, and (where the reference has them) the worst
    gradient leaf, BatchNorm and parameter errors, each with `ok`."""
    rows = []
    for i, (a, b) in enumerate(zip(ours, ref, strict=True)):
        row: dict[str, Any] = {"step": i + 1, "loss": a["loss"], "loss_ref": b["loss"]}
        row["loss_rel"] = abs(a["loss"] - b["loss"]) / max(abs(b["loss"]), 1e-30)
        row["loss_bound"] = loss_bound(i + 1, _float32_noise(b))
        row["lr"], row["lr_ref"] = a["lr"], b["lr"]
        checks = [row["loss_rel"] <= row["loss_bound"],
                  abs(a["lr"] - b["lr"]) <= 1e-6 * abs(b["lr"])]  # fmt: skip
        if "choices" in b:
            row["choices"], row["choices_ref"] = a["choices"], b["choices"]
            checks.append(a["choices"] == b["choices"])
        if "grads" in b:
            row.update(_gradient_errors(a["grads"], b["grads"]))
            checks.append(row["grad_ok"])
        if "state" in b:
            row.update(_state_errors(a["state"], b["state"], train_cfg))
            checks.append(row["param_ok"])
            if i == 0:  # later steps start from (slightly) different parameters
                checks.append(row["bn_ok"])
        row["ok"] = all(checks)
        rows.append(row)
    return rows


def _gradient_errors(ours: dict, ref: dict) -> dict:
    missing = sorted(set(ref) - set(ours))
    if missing:
        raise ValueError(f"gradients: reference leaves without a counterpart here: {missing[:5]}")
    scale = max(float(np.abs(g).max()) for g in ref.values())
    worst, worst_key, zero_worst, zero_leaves = 0.0, "", 0.0, 0
    for key, g_ref in ref.items():
        err = float(np.abs(ours[key].astype(np.float64) - g_ref).max())
        top = float(np.abs(g_ref).max())
        if top <= ZERO_GRAD_FRACTION * scale:
            zero_leaves += 1
            zero_worst = max(zero_worst, err / scale)
        elif err / top > worst:
            worst, worst_key = err / top, key
    return {
        "grad_leaves": len(ref),
        "grad_worst_rel": worst,
        "grad_worst_leaf": worst_key,
        "grad_zero_leaves": zero_leaves,
        "grad_zero_leaves_err": zero_worst,
        "grad_ok": worst <= GRAD_RTOL and zero_worst <= ZERO_GRAD_FRACTION,
    }


def _state_errors(ours: dict, ref: dict, train_cfg: TrainConfig) -> dict:
    bn = [k for k in ref if k.endswith(BN_SUFFIXES)]
    bn_err = max((float(np.abs(ours[k] - ref[k]).max()) for k in bn), default=0.0)
    ratios = []
    for key, value in ref.items():
        if key.endswith(BN_SUFFIXES) or key.endswith("num_batches_tracked") or key not in ours:
            continue
        if not key.endswith((".weight", ".bias")):
            continue
        diff = np.abs(ours[key].astype(np.float64) - value).reshape(-1)
        ratios.append(diff / _group_unit(key, train_cfg))
    ratios = np.concatenate(ratios) if ratios else np.zeros(1)
    quantile = float(np.quantile(ratios, PARAM_QUANTILE))
    largest = float(ratios.max())
    return {
        "bn_max_abs": bn_err,
        "bn_ok": bn_err <= BN_ATOL,
        "param_lr_q999": quantile,
        "param_lr_max": largest,
        "param_ok": quantile <= PARAM_LR_FRACTION and largest <= PARAM_LR_MAX,
    }


def _parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m o2a_jax.compare --train-step")
    p.add_argument("--config", required=True, help="official config.json or preset name")
    p.add_argument("--weights", required=True, help="torch-layout state dict")
    p.add_argument("--batch", required=True, help="npz with the official batch keys")
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--decay-steps", type=int, default=10, help="the poly schedule's horizon T")
    p.add_argument("--reference", help="folder with the official code's saved step figures")
    p.add_argument("--write-reference", help="save the port's figures in the reference layout")
    args = p.parse_args(argv)
    if args.steps < 1:
        p.error("--steps: expected >= 1")
    return args


def main(argv: list[str] | None = None) -> int:
    return run_refusing_bad_input(_compare_steps, _parse(argv))


def _compare_steps(args: argparse.Namespace) -> int:
    from o2a_jax.convert.formats import load_state_dict
    from o2a_jax.parity.batch_file import load_batch, to_pair_batch

    config = load_model_config(args.config)
    state_dict = {k: np.asarray(v) for k, v in load_state_dict(args.weights).items()}
    official = load_batch(args.batch)
    train_cfg = official_train_config(official["image"].shape[0], args.decay_steps, args.steps)
    ours = run_jax_steps(config, state_dict, to_pair_batch(official), train_cfg, args.steps)
    if args.reference:
        ref = read_reference(Path(args.reference), args.steps)
        source = args.reference
    else:
        ref = run_torch_steps(config, state_dict, official, train_cfg, args.steps)
        source = "eager-torch port (o2a_jax.parity.torch_model)"
        if args.write_reference:
            write_reference(ref, Path(args.write_reference))
    rows = compare_records(ours, ref, train_cfg)
    print(f"reference: {source}")
    print(f"{'step':>4} {'loss':>12} {'loss ref':>12} {'rel':>9} {'bound':>9} {'grad rel':>9} "
          f"{'bn abs':>9} {'p/lr q999':>9} {'p/lr max':>9} {'ok':>3}")  # fmt: skip
    for r in rows:
        cells = " ".join(
            f"{r[k]:>9.2e}" if k in r else f"{'-':>9}"
            for k in ("grad_worst_rel", "bn_max_abs", "param_lr_q999", "param_lr_max")
        )
        print(
            f"{r['step']:>4} {r['loss']:>12.7f} {r['loss_ref']:>12.7f} {r['loss_rel']:>9.2e} "
            f"{r['loss_bound']:>9.2e} {cells} {'yes' if r['ok'] else 'NO':>3}"
        )
        if "choices" in r:
            print(f"     chosen candidates {r['choices']} (reference {r['choices_ref']})")
    ok = all(r["ok"] for r in rows)
    print("PASS" if ok else "FAIL")
    print(json.dumps({"reference": source, "steps": rows, "ok": ok}))
    return EXIT_OK if ok else EXIT_FAIL


if __name__ == "__main__":
    sys.exit(main())
