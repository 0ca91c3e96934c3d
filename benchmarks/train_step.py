"""Train-step benchmark: throughput, data-wait share, and the planned sd15 memory per device.

Parts (each measurement in its own subprocess with its own XLA_FLAGS device count):
  throughput  steps/s and pairs/s of the compiled step on a fixed batch (no data loading), for
              the `tiny` and `mid` configs on 1 and 8 simulated CPU devices;
  data        share of step time spent waiting for the next batch (loader with prefetch) for
              the synthetic stream (measured in the throughput rows) and for shard files
              written from it (target < 5 %);
  sd15        the full-size train step lowered and compiled (never executed) at batch 12 per
              device: XLA's memory analysis per device for float32, bf16, bf16 + remat on one
              device, and bf16 + remat on 8 simulated devices with a replicated optimizer
              state and with ZeRO-2 (train.shard_optimizer_state: moments and gradients
              split over `data`), the last also compiled with XLA:CPU's memory-oriented
              scheduler (MEMORY_SCHEDULER) (target: bf16 + remat within 16 GB, a TPU v5e
              chip). The figures are XLA:CPU's buffer assignment; a TPU compile plans its own.

usage: python benchmarks/train_step.py [--quick] [--parts throughput,data,sd15] [--steps N]
Prints a table, the machine, then one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import common

from o2a_jax import host_memory

GIB = 1024**3
# XLA:CPU's default scheduler orders the step for thread concurrency and starts the
# rematerialised recomputations of several UNet blocks early, so they are live at once (5.2 GB
# of the sd15 bf16 + remat peak, measured from the buffer live ranges); this flag selects its
# memory-oriented order, as an accelerator backend's memory-aware scheduler would.
MEMORY_SCHEDULER = "--xla_cpu_enable_concurrency_optimized_scheduler=false"


def worker_throughput(spec: dict) -> dict:
    """Compiled-step throughput on one fixed batch, then with the loader (data-wait share)."""
    import jax

    from o2a_jax.data.shards import ShardedPairSource, write_shards
    from o2a_jax.data.source_factory import open_source
    from o2a_jax.train import sharding

    cfg = common.experiment(spec["config"], spec.get("overrides", []))
    source = open_source(cfg.data)
    if spec.get("source") == "shards":
        folder = Path(tempfile.mkdtemp(prefix="o2a_bench_shards_"))
        n = cfg.train.global_batch_size * (spec["steps"] + 2)
        write_shards(
            source,
            folder,
            2,
            crop_size=cfg.data.crop_size,
            max_symmetries=cfg.data.max_symmetries,
            max_pairs=n,
        )
        source = ShardedPairSource(folder)
    run = common.first_step(cfg, source)
    out = {
        "compile_s": run.compile_s,
        "devices": run.mesh.size,
        "config": spec["config"],
        "source": spec.get("source", "synthetic"),
    }
    if spec.get("fixed", True):
        dt = common.fixed_batch_seconds(run, spec["steps"])
        out.update(step_s=dt, steps_per_s=1 / dt, pairs_per_s=cfg.train.global_batch_size / dt)
    wait, t0 = 0.0, time.perf_counter()
    for _ in range(spec["steps"]):
        t = time.perf_counter()
        batch = sharding.host_to_global(next(run.loader), run.mesh)
        wait += time.perf_counter() - t
        run.state, m = run.compiled(run.state, batch, run.rng)
        jax.block_until_ready(m)
    total = time.perf_counter() - t0
    # no loader.close(): PairLoader.close() can deadlock when its prefetch queue is full
    # (o2a_jax/data/loader.py `out.put(None)`); this worker process exits right after.
    out.update(loop_step_s=total / spec["steps"], data_wait_share=wait / total)
    return out


def worker_memory(spec: dict) -> dict:
    """Compile (no execution) the sd15 step at batch 12 per device; XLA memory per device."""
    overrides = [f"train.global_batch_size={12 * spec['devices']}", *spec["overrides"]]
    from o2a_jax.hardware import memory_figures
    from o2a_jax.tpu_compile import batch_structs
    from o2a_jax.train import sharding

    cfg = common.experiment("sd15", overrides)
    mesh, built = common.train_setup(cfg)
    batch = batch_structs(cfg, cfg.train.global_batch_size, sharding.batch_sharding(mesh))
    t0 = time.perf_counter()
    compiled = built.step.lower(built.abstract, batch, common.rng_struct(mesh)).compile()
    out = memory_figures(compiled)
    out.update(compile_s=time.perf_counter() - t0, variant=spec["variant"], devices=mesh.size)
    return out


WORKERS = {"throughput": worker_throughput, "memory": worker_memory}


def _run_worker(kind: str, spec: dict, devices: int, timeout: int, cache: str) -> dict:
    """`WORKERS[kind](spec)` in a subprocess on `devices` simulated CPU devices."""
    flags = f"--xla_force_host_platform_device_count={devices} {spec.get('xla_flags', '')}"
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        XLA_FLAGS=flags.strip(),
        JAX_COMPILATION_CACHE_DIR=cache,
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
    )
    return common.run_worker(__file__, {**spec, "kind": kind}, env, timeout)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--quick",
        action="store_true",
        help="tiny only, few steps, sd15 skipped unless named in --parts",
    )
    p.add_argument("--parts", default=None, help="comma list of throughput,data,sd15")
    p.add_argument("--steps", type=int, default=None, help="timed steps per measurement")
    p.add_argument("--timeout", type=int, default=3600, help="seconds per subprocess")
    p.add_argument(
        "--cache",
        default=str(Path(tempfile.gettempdir()) / "o2a_bench_jax_cache"),
        help="persistent compilation cache shared by the measurement subprocesses",
    )
    p.add_argument("--worker", help=argparse.SUPPRESS)
    args = p.parse_args()
    if common.dispatch_worker(args, lambda spec: WORKERS[spec["kind"]](spec)):
        return 0

    parts = args.parts or ("throughput,data" if args.quick else "throughput,data,sd15")
    parts = parts.split(",")
    steps = args.steps or (3 if args.quick else 20)
    configs = ["tiny"] if args.quick else ["tiny", "mid"]
    results: dict = {"throughput": [], "data": [], "sd15": []}
    if "throughput" in parts:
        for name in configs:
            for devices in (1, 8):
                spec = {"config": name, "steps": steps}
                results["throughput"].append(
                    _run_worker("throughput", spec, devices, args.timeout, args.cache)
                )
    if "data" in parts:  # the throughput rows measure the synthetic stream; add shard files
        spec = {"config": "tiny", "steps": steps, "source": "shards", "fixed": False}
        results["data"].append(_run_worker("throughput", spec, 1, args.timeout, args.cache))
    if "sd15" in parts:
        bf16_remat = ["model.dtype=bfloat16", "model.remat=true"]
        for variant, devices, ov in (
            ("bf16+remat", 1, bf16_remat),
            ("bf16", 1, ["model.dtype=bfloat16", "model.remat=false"]),
            ("float32", 1, ["model.dtype=float32", "model.remat=false"]),
            ("bf16+remat", 8, bf16_remat + ["train.shard_optimizer_state=false"]),
            ("bf16+remat+zero2", 8, bf16_remat + ["train.shard_optimizer_state=true"]),
            ("bf16+remat+zero2/memsched", 8, bf16_remat + ["train.shard_optimizer_state=true"]),
        ):
            spec = {"devices": devices, "overrides": ov, "variant": variant}
            if variant.endswith("/memsched"):
                spec["xla_flags"] = MEMORY_SCHEDULER
            results["sd15"].append(_run_worker("memory", spec, devices, args.timeout, args.cache))

    print(
        f"{'config':8s} {'dev':>3s} {'compile s':>9s} {'steps/s':>8s} {'pairs/s':>8s} "
        f"{'loop s':>7s} {'data wait':>9s}"
    )
    for r in results["throughput"] + results["data"]:
        if "error" in r:
            print(f"{r.get('config', '?'):8s} error: {r['error']}")
            continue
        label = r["config"] if r["source"] == "synthetic" else f"{r['config']}/shd"
        print(
            f"{label:8s} {r['devices']:3d} {r['compile_s']:9.1f} "
            f"{r.get('steps_per_s', float('nan')):8.3f} {r.get('pairs_per_s', float('nan')):8.2f} "
            f"{r['loop_step_s']:7.3f} {100 * r['data_wait_share']:8.1f}%"
        )
    for r in results["sd15"]:
        if "error" in r:
            print(f"sd15 {r.get('variant')}: error: {r['error']}")
            continue
        print(
            f"sd15 {r['variant']:16s} {r['devices']} dev, batch 12/device: peak "
            f"{r['peak_bytes'] / GIB:6.2f} GiB "
            f"(args {r['argument_bytes'] / GIB:.2f}, temp "
            f"{r['temp_bytes'] / GIB:.2f}) fits 16 GB: "
            f"{r['peak_bytes'] < 16e9}"
        )
    machine = common.machine(device="cpu (simulated devices per row)")
    print("machine:", machine)
    print(json.dumps({"benchmark": "train_step", "machine": machine, "steps": steps, **results}))
    return 0


if __name__ == "__main__":
    host_memory.reexec_with_huge_pages()  # once, before any XLA buffer exists
    sys.exit(main())
