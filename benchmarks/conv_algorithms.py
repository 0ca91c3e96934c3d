"""3 x 3 stride-1 convolution algorithms on XLA:CPU at the One2Any layer shapes (192 x 192 input).

    python benchmarks/conv_algorithms.py                  # batch 1 and 4, all shapes
    python benchmarks/conv_algorithms.py --batches 1 --shapes vae_192 roc_192 --repeats 3

Per shape (map side, Cin -> O, same padding 1) and batch, times the jitted forward of:
  lax    `lax.conv_general_dilated` (XLA's convolution kernel)
  im2col 9 shifted slices concatenated on channels + one matmul (o2a_jax.nn.conv; skipped
         where its patch matrix would exceed IM2COL_MAX_BYTES)
  wino2  Winograd F(2x2, 3x3) (o2a_jax.nn.winograd, default chunk size)
  wino4  Winograd F(4x4, 3x3)
  auto   `conv2d_nhwc`, i.e. what the model layers pick for this shape (Winograd on)
float32 operands and output; random inputs and kernel placed on the device first, one
compilation per (shape, batch, algorithm), one warm-up call, then `--repeats` timed calls
(each ends with block_until_ready); min and median reported. The machine is shared, so each
row also records the cores other processes kept busy meanwhile (/proc/stat). GFLOP/s counts
the direct convolution's 2 * 9 * Cin * O multiply-adds per output pixel for every algorithm.
Each algorithm's relative L2 error against `lax` is printed next to its time.

Prints a table, the machine, then one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import common
import jax
import jax.numpy as jnp
import numpy as np
from common import machine_busy_s
from jax import lax

from o2a_jax import host_memory
from o2a_jax.nn import conv
from o2a_jax.nn.winograd import winograd_conv3x3

# name: (map side, Cin, O); the One2Any (sd15) 3 x 3 stride-1 convs at 192 x 192 input.
SHAPES = {
    "vae_192": (192, 128, 128),
    "vae_96": (96, 256, 256),
    "vae_48": (48, 512, 512),
    "vae_24": (24, 512, 512),
    "unet_24": (24, 320, 320),
    "unet_12": (12, 640, 640),
    "unet_6": (6, 1280, 1280),
    "roc_192": (192, 192, 192),
    # Threshold probes: few channels (the VAE's conv_in, the ROC head's last conv, a 32-wide map).
    "vae_in": (192, 3, 128),
    "roc_out": (192, 192, 3),
    "narrow_192": (192, 32, 32),
}
IM2COL_MAX_BYTES = 256 << 20  # im2col's patch matrix is skipped beyond this (9x the input)
PAD = ((1, 1), (1, 1))
ALGORITHMS = {
    "lax": lambda x, k: lax.conv_general_dilated(
        x,
        k,
        (1, 1),
        PAD,
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        preferred_element_type=jnp.float32,
    ),  # fmt: skip
    "im2col": lambda x, k: conv._im2col_conv(x, k, 1, PAD),
    "wino2": lambda x, k: winograd_conv3x3(x, k, PAD, tile=2),
    "wino4": lambda x, k: winograd_conv3x3(x, k, PAD, tile=4),
    "auto": lambda x, k: conv.conv2d_nhwc(x, k, 1, PAD),
}


def _own_cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def time_algorithm(fn, x, k, repeats: int) -> tuple[dict, jax.Array]:
    compiled = jax.jit(fn).lower(x, k).compile()
    out = compiled(x, k).block_until_ready()
    walls, others = [], []
    for _ in range(repeats):
        b0, c0, t0 = machine_busy_s(), _own_cpu_s(), time.perf_counter()
        compiled(x, k).block_until_ready()
        wall = time.perf_counter() - t0
        own = _own_cpu_s() - c0
        walls.append(wall)
        others.append(max(machine_busy_s() - b0 - own, 0.0) / wall)
    return {
        "min_ms": round(1e3 * min(walls), 2),
        "median_ms": round(1e3 * statistics.median(walls), 2),
        "others_cores_median": round(statistics.median(others), 2),
    }, out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 4])
    p.add_argument("--shapes", nargs="+", default=list(SHAPES), choices=list(SHAPES))
    p.add_argument("--algorithms", nargs="+", default=list(ALGORITHMS), choices=list(ALGORITHMS))
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument(
        "--quick", action="store_true", help="smoke run: two UNet shapes, batch 1, one repeat"
    )
    args = p.parse_args()
    if args.quick:
        args.batches, args.repeats, args.shapes = [1], 1, ["unet_24", "unet_12"]
    if args.repeats < 1:
        raise ValueError(f"--repeats: expected >= 1, got {args.repeats}")
    rng = np.random.default_rng(0)
    rows = []
    for name in args.shapes:
        side, cin, cout = SHAPES[name]
        k = jax.device_put(rng.standard_normal((3, 3, cin, cout)).astype(np.float32) / cin**0.5)
        for b in args.batches:
            x = jax.device_put(rng.standard_normal((b, side, side, cin)).astype(np.float32))
            gflop = 2 * 9 * cin * cout * b * side * side / 1e9
            ref = None
            for algo in args.algorithms:
                if algo == "im2col" and 4 * 9 * x.size > IM2COL_MAX_BYTES:
                    continue
                row, out = time_algorithm(ALGORITHMS[algo], x, k, args.repeats)
                if ref is None:
                    ref = out
                err = float(jnp.linalg.norm(out - ref) / jnp.linalg.norm(ref))
                row.update(
                    shape=name, batch=b, side=side, cin=cin, cout=cout, algorithm=algo,
                    gflop=round(gflop, 3), rel_l2_vs_first=err,
                    gflops_per_s=round(gflop / (row["min_ms"] / 1e3), 1),
                )  # fmt: skip
                rows.append(row)
                print(
                    f"{name:>8} b{b} {algo:>6}: min {row['min_ms']:9.2f} ms, median "
                    f"{row['median_ms']:9.2f} ms, others {row['others_cores_median']:.2f} cores",
                    flush=True,
                )
                del out
    print()
    print("| shape | batch | HxW | Cin->O | algorithm | min ms | median ms | x lax (min) "
          "| GFLOP/s (direct-equiv) | rel L2 vs first | others' cores |")  # fmt: skip
    print("|---|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|")
    base = {(r["shape"], r["batch"]): r["min_ms"] for r in rows if r["algorithm"] == "lax"}
    for r in rows:
        ref_ms = base.get((r["shape"], r["batch"]))
        speed = f"{ref_ms / r['min_ms']:.2f}" if ref_ms else "-"
        r["speedup_vs_lax_min"] = round(ref_ms / r["min_ms"], 3) if ref_ms else None
        print(
            f"| {r['shape']} | {r['batch']} | {r['side']}x{r['side']} | {r['cin']}->{r['cout']} "
            f"| {r['algorithm']} | {r['min_ms']:.1f} | {r['median_ms']:.1f} | {speed} "
            f"| {r['gflops_per_s']:.0f} | {r['rel_l2_vs_first']:.1e} "
            f"| {r['others_cores_median']:.2f} |"
        )
    machine = common.machine(
        xla_flags=os.environ.get("XLA_FLAGS", ""), host_memory=host_memory.describe()
    )
    print()
    for key, val in machine.items():
        print(f"{key}: {val}")
    print(json.dumps({"benchmark": "conv_algorithms", "machine": machine, "results": rows}))


if __name__ == "__main__":
    common.run_cpu_benchmark(main)
