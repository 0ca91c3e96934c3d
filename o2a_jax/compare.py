"""Comparison study: run the Flax One2Any on torch-fixture inputs and compare with its outputs.

    python -m o2a_jax.compare --config CONFIG --weights STATE_DICT --inputs inputs.npz \\
        --reference outputs.npz [--tolerance 1e-4] [--dtype float32|bfloat16]

CONFIG is an official-style config.json (like parity_tiny_a/config.json) or a preset name
(tiny, parity_tiny_a, sd15). STATE_DICT is a torch-layout state dict (.npz or .safetensors),
converted strictly by `torch_state_dict_to_flax`. Inputs and 4-D reference arrays are NCHW
(`--layout nhwc` for NHWC files); `ref_tokens` is (B, N, C).

Prints one row per array present in both the reference and the model outputs (max-abs error,
relative error = max-abs / max |ref|), then a JSON object keyed by array name as the last line.
Exit status: 0 when pred_nocs' max-abs error is within --tolerance, 1 when it is not (the other
arrays are reported, not judged: their scales differ; see the fixture README for their bounds),
2 on input it cannot read.

    python -m o2a_jax.compare --train-step --config CONFIG --weights STATE_DICT --batch B.npz

compares training steps instead (o2a_jax.parity.train_step).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from o2a_jax.command import EXIT_MISMATCH, EXIT_OK, run_main, run_refusing_bad_input
from o2a_jax.convert.formats import load_state_dict
from o2a_jax.convert.torch_layout import torch_state_dict_to_flax
from o2a_jax.models.config import ModelConfig, load_model_config
from o2a_jax.models.one2any import One2Any

JUDGED = "pred_nocs"
EXIT_FAIL = EXIT_MISMATCH


@functools.lru_cache(maxsize=4)
def forward_fn(config: ModelConfig, dtype: str):
    """Jitted (variables, query NHWC, ref_cond NHWC) -> outputs with all intermediates.

    Cached per (config, dtype) so that repeated comparisons reuse one compilation.
    """
    model = One2Any(config, dtype=jnp.dtype(dtype))

    def run(variables, query_rgb, ref_cond):
        return model.apply(variables, query_rgb, ref_cond, train=False, return_intermediates=True)

    return jax.jit(run)


def to_nhwc(x: np.ndarray) -> np.ndarray:
    return np.transpose(x, (0, 2, 3, 1)) if x.ndim == 4 else x


def run_model(
    config: ModelConfig, variables: Any, query_rgb: np.ndarray, ref_cond: np.ndarray, dtype: str
) -> dict[str, np.ndarray]:
    """NHWC inputs -> float32 numpy outputs (NHWC; ref_tokens (B, N, C))."""
    out = forward_fn(config, dtype)(variables, query_rgb, ref_cond)
    return {k: np.asarray(v, np.float32) for k, v in out.items()}


def compare_arrays(
    outputs: dict[str, np.ndarray], reference: dict[str, np.ndarray]
) -> dict[str, dict[str, Any]]:
    """Per common array: max_abs, mean_abs, rel (= max_abs / max |ref|), ref_max_abs, shape."""
    report = {}
    for name, ref in reference.items():
        if name not in outputs:
            continue
        got = outputs[name]
        if got.shape != ref.shape:
            raise ValueError(f"{name}: model output {got.shape} vs reference {ref.shape}")
        err = np.abs(got.astype(np.float64) - ref.astype(np.float64))
        ref_max = float(np.max(np.abs(ref)))
        report[name] = {
            "max_abs": float(err.max()),
            "mean_abs": float(err.mean()),
            "rel": float(err.max() / ref_max) if ref_max > 0 else float("inf"),
            "ref_max_abs": ref_max,
            "shape": list(ref.shape),
        }
    return report


def _parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m o2a_jax.compare", description=__doc__.split("\n")[0]
    )
    p.add_argument("--config", required=True, help="official config.json or preset name")
    p.add_argument(
        "--weights",
        required=True,
        help="torch-layout state dict (.npz, .safetensors, or .ckpt/.pth with the torch extra)",
    )
    p.add_argument("--inputs", required=True, help="npz with query_rgb and ref_cond")
    p.add_argument("--reference", required=True, help="npz with reference outputs")
    p.add_argument("--tolerance", type=float, default=1e-4, help="max-abs bound on pred_nocs")
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32")
    p.add_argument("--layout", choices=("nchw", "nhwc"), default="nchw")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--train-step" in argv:
        from o2a_jax.parity import train_step

        return train_step.main([a for a in argv if a != "--train-step"])
    return run_refusing_bad_input(_compare_forward, _parse(argv))


def _compare_forward(args: argparse.Namespace) -> int:
    config = load_model_config(args.config)
    variables = torch_state_dict_to_flax(load_state_dict(args.weights), config)
    conv = to_nhwc if args.layout == "nchw" else (lambda x: x)
    with np.load(args.inputs) as f:
        query_rgb = conv(f["query_rgb"]).astype(np.float32)
        ref_cond = conv(f["ref_cond"]).astype(np.float32)
    with np.load(args.reference) as f:
        reference = {k: conv(f[k]) for k in f.files}
    if JUDGED not in reference:
        raise ValueError(f"--reference: {args.reference} has no {JUDGED!r} array")
    outputs = run_model(config, variables, query_rgb, ref_cond, args.dtype)
    report = compare_arrays(outputs, reference)
    print(f"{'array':<20} {'shape':<22} {'max_abs':>10} {'rel':>10} {'max|ref|':>10}")
    for name, r in report.items():
        shape = "x".join(map(str, r["shape"]))
        print(
            f"{name:<20} {shape:<22} {r['max_abs']:>10.3e} {r['rel']:>10.3e} "
            f"{r['ref_max_abs']:>10.3g}"
        )
    ok = report[JUDGED]["max_abs"] <= args.tolerance
    verdict = "PASS" if ok else "FAIL"
    print(f"{verdict}: {JUDGED} max-abs {report[JUDGED]['max_abs']:.3e} vs {args.tolerance:g}")
    print(json.dumps(report))
    return EXIT_OK if ok else EXIT_FAIL


def entry_point() -> None:
    """`o2a-compare` / `python -m o2a_jax.compare` (huge pages on the CPU backend)."""
    run_main(main, huge_pages=True)


if __name__ == "__main__":
    entry_point()
