"""End-to-end inference latency per query: crop + model + pose solver, CPU, full-size model.

    python benchmarks/inference.py [--preset sd15] [--batches 1 16] [--repeats 3]

For each batch size B: `PoseEstimator.estimate(reference, [query] * B)` on full-resolution
640 x 480 synthetic views (host crop of every query, the jitted model forward and the jitted
RANSAC solver, results back on the host). The first call includes compilation; the steady
state is the median of `--repeats` further calls; `--breakdown` also times each stage alone
(host crop, jitted model forward, jitted solver). Weights are random (the cost of dense fp32
kernels does not depend on their values), drawn without compiling the model's init.

Baseline (torch_baseline.md, official PyTorch model, same 2-core machine class): forward alone
2787 ms at batch 1 and 2097 ms per sample at batch 4 (no batch-16 number; batch 4 is the
closest), official pose solver 15.6 ms per solve. Target: steady-state end-to-end time per
query below the PyTorch forward time alone.

Prints a table, the machine, and one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import common
import jax
import numpy as np

from o2a_jax import host_memory
from o2a_jax.data.synthetic.config import SyntheticConfig
from o2a_jax.data.synthetic.generator import SyntheticPairSource
from o2a_jax.inference.estimator import Frame, PoseEstimator
from o2a_jax.inference.predictors import model_predictor
from o2a_jax.inference.solver import make_solver
from o2a_jax.models.config import preset
from o2a_jax.models.one2any import One2Any
from o2a_jax.models.structure import host_init

TORCH_FORWARD_MS_PER_SAMPLE = {1: 2787.0, 4: 2097.0}
TORCH_SOLVER_MS = 15.6


def views(seed: int) -> tuple[Frame, Frame]:
    cfg = SyntheticConfig(
        seed=seed, image_size=480, num_objects=4, num_heldout_pairs=1, max_triangles=1500
    )
    pair = SyntheticPairSource(cfg, "heldout").generate(0)
    # a 640 x 480 frame: the square render padded on the right with background
    frames = []
    for view in (pair.ref.view, pair.query.view):
        pad = ((0, 0), (0, 160))
        frames.append(
            Frame(
                np.pad(view.rgb, pad + ((0, 0),)),
                np.pad(view.depth, pad),
                np.pad(view.mask, pad),
                view.K,
            )
        )
    return frames[0], frames[1]


def _median_s(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def components(
    estimator: PoseEstimator, model, reference, queries, repeats: int
) -> dict[str, float]:
    """Steady-state ms per call of the three stages alone: host crop, model, solver."""
    crop_s = _median_s(lambda: estimator.prepare(reference, queries), repeats)
    records, _ = estimator.prepare(reference, queries)
    batch = {
        k: jax.device_put(np.stack([r[k] for r in records]))
        for k in ("ref_rgb", "ref_roc", "ref_mask", "query_rgb")
    }
    forward = jax.jit(model_predictor(model))
    dev_vars = estimator.variables  # on the device, in the inference layout `estimate` uses
    jax.block_until_ready(forward(dev_vars, batch))  # compile
    model_s = _median_s(lambda: forward(dev_vars, batch), repeats)
    roc = np.stack([r["query_roc"] for r in records])
    n = len(records)
    source = jax.device_put((roc.reshape(n, -1, 3) - 0.5).astype(np.float32))
    target = jax.device_put(np.stack([r["query_points"] for r in records]).reshape(n, -1, 3))
    mask = jax.device_put(np.stack([r["query_mask"] for r in records]).reshape(n, -1))
    solve = jax.jit(make_solver())
    key, size = jax.random.key(0), jax.device_put(np.full(n, 0.1, np.float32))
    jax.block_until_ready(solve(source, target, mask, key, size))  # compile
    solver_s = _median_s(lambda: solve(source, target, mask, key, size), repeats)
    return {"crop_ms": 1000 * crop_s, "model_ms": 1000 * model_s, "solver_ms": 1000 * solver_s}


def torch_per_sample(batch: int) -> float:
    return TORCH_FORWARD_MS_PER_SAMPLE.get(batch, TORCH_FORWARD_MS_PER_SAMPLE[4])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="sd15")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--crop-size", type=int, default=192)
    parser.add_argument(
        "--dtype",
        default="float32",
        choices=["float32", "bfloat16"],
        help="model compute dtype (parameters stay float32)",
    )
    parser.add_argument(
        "--breakdown",
        action="store_true",
        help="also time the host crop, the model and the solver alone",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="smoke run: the tiny preset, 64 x 64 crops, batch 1, one repeat, with --breakdown",
    )
    args = parser.parse_args()
    if args.quick:
        args.preset, args.crop_size, args.batches, args.repeats = "tiny", 64, [1], 1
        args.breakdown = True

    config = preset(args.preset).replace(dtype=args.dtype)
    t0 = time.perf_counter()
    variables = host_init(config)
    setup_s = time.perf_counter() - t0
    reference, query = views(seed=0)
    rows = []
    for batch in args.batches:
        estimator = PoseEstimator(
            One2Any(config), variables, crop_size=args.crop_size, batch_size=batch
        )
        queries = [query] * batch
        t0 = time.perf_counter()
        results = estimator.estimate(reference, queries)
        first = time.perf_counter() - t0
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            estimator.estimate(reference, queries)
            times.append(time.perf_counter() - t0)
        steady = statistics.median(times)
        per_query_ms = 1000.0 * steady / batch
        parts = (
            components(estimator, One2Any(config), reference, queries, args.repeats)
            if args.breakdown
            else {}
        )
        # torch_baseline.md times the sd15 model: no comparison for other presets
        torch_ms = torch_per_sample(batch) if args.preset == "sd15" else None
        rows.append({
            "batch": batch,
            "first_call_s": first,
            "steady_call_ms": 1000.0 * steady,
            "steady_min_max_ms": [1000.0 * min(times), 1000.0 * max(times)],
            "steady_per_query_ms": per_query_ms,
            "torch_forward_per_sample_ms": torch_ms,
            "speedup_vs_torch_forward": None if torch_ms is None else torch_ms / per_query_ms,
            "valid": sum(r.valid for r in results),
            **parts,
        })  # fmt: skip
        del estimator

    print(
        f"One2Any end-to-end inference ({args.preset}, {args.dtype}, crop {args.crop_size}, CPU, "
        "random weights, 640x480 views)"
    )
    print(
        "| batch | first call (compile) s | steady call ms | per query ms | "
        "torch forward per sample ms | speed-up |"
    )
    print("|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        torch_ms, speedup = r["torch_forward_per_sample_ms"], r["speedup_vs_torch_forward"]
        print(
            f"| {r['batch']} | {r['first_call_s']:.1f} | {r['steady_call_ms']:.0f} | "
            f"{r['steady_per_query_ms']:.0f} | "
            + ("- | - |" if torch_ms is None else f"{torch_ms:.0f} | {speedup:.2f}x |")
        )
    for r in rows:
        if "model_ms" in r:
            print(
                f"batch {r['batch']} stages alone (ms per call): crop {r['crop_ms']:.1f}, "
                f"model {r['model_ms']:.0f}, solver {r['solver_ms']:.1f}"
            )
    print(
        f"(torch batch-16 has no baseline: compared with its batch-4 per-sample time; "
        f"torch pose solver alone {TORCH_SOLVER_MS} ms per solve)"
    )
    machine = common.machine(host_memory=host_memory.describe())
    print(f"machine: {machine}")
    print(
        json.dumps(
            {
                "benchmark": "inference",
                "preset": args.preset,
                "dtype": args.dtype,
                "setup_s": setup_s,
                "rows": rows,
                "machine": machine,
            }
        )
    )


if __name__ == "__main__":
    common.run_cpu_benchmark(main)
