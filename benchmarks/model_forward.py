"""Full-size One2Any forward on CPU: compile time, latency, throughput, achieved GFLOP/s.

    python benchmarks/model_forward.py            # batch 1 and 4, float32 and bfloat16
    python benchmarks/model_forward.py --quick    # batch 1, float32 only

Random weights (host_init: no init compilation), 192 x 192 inputs, `train=False`. FLOPs per
image: 279.68 GFLOPs (torch FlopCounterMode, convolutions and matmuls only; torch_baseline.md).
Torch eager CPU baseline on this machine class (torch_baseline.md): 2787 ms at batch 1,
8386 ms at batch 4. Prints a table, the machine, then one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from o2a_jax.models.config import sd15
from o2a_jax.models.one2any import One2Any
from o2a_jax.models.structure import host_init

GFLOPS_PER_IMAGE = 279.68
TORCH_MS = {1: 2787.0, 4: 8386.0}


def bench(model: One2Any, variables, batch: int, size: int, repeats: int) -> dict:
    rng = np.random.default_rng(0)
    q = jnp.asarray(rng.uniform(size=(batch, size, size, 3)).astype(np.float32))
    r = jnp.asarray(rng.uniform(size=(batch, size, size, 7)).astype(np.float32))
    fn = jax.jit(lambda v, q, r: model.apply(v, q, r, train=False)["pred_nocs"])
    t0 = time.perf_counter()
    compiled = fn.lower(variables, q, r).compile()
    compile_s = time.perf_counter() - t0
    compiled(variables, q, r).block_until_ready()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        compiled(variables, q, r).block_until_ready()
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    row = {
        "batch": batch,
        "compile_s": round(compile_s, 2),
        "median_ms": round(1e3 * med, 1),
        "min_ms": round(1e3 * min(times), 1),
        "max_ms": round(1e3 * max(times), 1),
        "images_per_s": round(batch / med, 3),
        "gflops_per_s": round(GFLOPS_PER_IMAGE * batch / med, 1),
    }
    if batch in TORCH_MS:
        row["torch_ms"] = TORCH_MS[batch]
        row["ratio_to_torch"] = round(1e3 * med / TORCH_MS[batch], 3)
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="batch 1, float32 only")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 4])
    p.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--size", type=int, default=192)
    args = p.parse_args()
    batches, dtypes = ([1], ["float32"]) if args.quick else (args.batches, args.dtypes)

    cfg = sd15()
    t0 = time.perf_counter()
    variables = host_init(cfg, seed=0, convert=jnp.asarray)
    init_s = time.perf_counter() - t0
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(variables["params"]))

    rows = []
    for dtype in dtypes:
        model = One2Any(cfg, dtype=jnp.dtype(dtype))
        for b in batches:
            row = {"dtype": dtype, **bench(model, variables, b, args.size, args.repeats)}
            rows.append(row)
            print(
                f"{dtype:>9} b{b}: compile {row['compile_s']:7.1f} s  median "
                f"{row['median_ms']:8.1f} ms ({row['min_ms']:.0f}-{row['max_ms']:.0f})  "
                f"{row['images_per_s']:6.3f} img/s  {row['gflops_per_s']:6.1f} GFLOP/s  "
                f"x{row.get('ratio_to_torch', float('nan')):.3f} of torch",
                flush=True,
            )
    machine = {
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "device": str(jax.devices()[0]),
        "load_avg_1m": os.getloadavg()[0],
    }
    print(f"machine: {machine}")
    print(f"sd15 params: {n_params:,}; host init + transfer {init_s:.1f} s; size {args.size}")
    print(json.dumps({"benchmark": "model_forward", "machine": machine, "results": rows}))


if __name__ == "__main__":
    main()
