"""Compile-only GPU figures: the real train step compiled for one NVIDIA GPU on a host without one.

With jax's CUDA plugin installed (the `cuda` extra) and no GPU or driver, jax compiles for a GPU
described by an XLA `GpuTargetConfig` text proto (`jax.experimental.topologies.get_topology_desc(
platform="cuda", target_config=...)`). The program is the one `train.py` runs (`o2a_jax.train.
setup`, via `o2a_jax.tpu_compile.train_step_program`), lowered on ShapeDtypeStructs and compiled
by the GPU compiler, which reports per-device memory (`memory_analysis`). Its `cost_analysis()`
is empty for such a program, so FLOPs come from XLA's HLO cost analysis of the same step lowered
for one CPU device at the same batch with XLA's convolutions (no compile), and HBM bytes from the
GPU program's optimized HLO (`hlo_traffic`: each top-level op's operands and outputs). No
autotuning happens without a device (and Triton GEMMs are off, see `_run`): a real GPU compile
may pick other kernels.

usage (in a venv with `pip install -e ".[cuda]"`; never in CI):
  JAX_SKIP_CUDA_CONSTRAINTS_CHECK=1 CUDA_VISIBLE_DEVICES=-1 python benchmarks/gpu_compile.py \\
      --config sd15 --gpu h100 --batches 12,24 --set model.activation_dtype=bfloat16
Each row compiles in its own subprocess (a compile that fails loses one row, not the table).
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import common

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from o2a_jax.hardware import (  # noqa: E402
    GIB,
    DevicePeak,
    cost_figures,
    device_peak,
    memory_figures,
    roofline,
)


@dataclass(frozen=True)
class Gpu:
    """What XLA's GPU compiler is told of one GPU (its device description: memory in bytes as
    the CUDA runtime reports it, cores, caches); its dense bf16 peak and HBM bandwidth are the
    `o2a_jax.hardware` entry of `description` (`peak`, resolved here: an entry missing from the
    table fails at import)."""

    name: str
    memory_bytes: int
    core_count: int
    compute_capability: tuple[int, int]
    clock_ghz: float
    l2_bytes: int
    shared_per_core: int
    shared_per_block_optin: int
    description: str
    peak: DevicePeak = field(init=False)

    def __post_init__(self) -> None:
        found = device_peak(self.description)
        if found is None:
            raise KeyError(f"{self.description!r}: not in o2a_jax.hardware's table")
        object.__setattr__(self, "peak", found)  # frozen: set once, here


# The CUDA runtime's device properties of the SXM parts (XLA's gpu_specs list the same fields).
GPUS = {
    gpu.name: gpu
    for gpu in (
        Gpu(
            name="h100",
            memory_bytes=84_978_434_048,
            core_count=132,
            compute_capability=(9, 0),
            clock_ghz=1.98,
            l2_bytes=52_428_800,
            shared_per_core=233_472,
            shared_per_block_optin=232_448,
            description="NVIDIA H100 80GB HBM3",
        ),
        Gpu(
            name="a100",
            memory_bytes=85_899_345_920,
            core_count=108,
            compute_capability=(8, 0),
            clock_ghz=1.41,
            l2_bytes=41_943_040,
            shared_per_core=167_936,
            shared_per_block_optin=166_912,
            description="NVIDIA A100-SXM4-80GB",
        ),
    )
}


def target_config(gpu: Gpu) -> str:
    """The `GpuTargetConfig` text proto of `gpu` (the fields XLA's GPU compiler reads)."""
    major, minor = gpu.compute_capability
    return f"""gpu_device_info {{
  threads_per_block_limit: 1024
  threads_per_warp: 32
  shared_memory_per_block: 49152
  shared_memory_per_core: {gpu.shared_per_core}
  threads_per_core_limit: 2048
  core_count: {gpu.core_count}
  fpus_per_core: 128
  block_dim_limit_x: 2147483647
  block_dim_limit_y: 65535
  block_dim_limit_z: 65535
  memory_bandwidth: {int(gpu.peak.hbm_bytes_per_s)}
  l2_cache_size: {gpu.l2_bytes}
  clock_rate_ghz: {gpu.clock_ghz}
  device_memory_size: {gpu.memory_bytes}
  shared_memory_per_block_optin: {gpu.shared_per_block_optin}
  cuda_compute_capability {{ major: {major} minor: {minor} }}
  registers_per_core_limit: 65536
  registers_per_block_limit: 65536
}}
platform_name: "CUDA"
dnn_version_info {{ major: 9 minor: 8 }}
device_description_str: "{gpu.description}"
"""


def gpu_devices(gpu: Gpu) -> list:
    """One compile-target device of `gpu` (needs the CUDA plugin; no GPU needed)."""
    from jax.experimental import topologies

    desc = topologies.get_topology_desc(
        platform="cuda", target_config=target_config(gpu), topology="1x1x1"
    )
    return list(desc.devices)


def step_flops(cfg, batch: int) -> float:
    """FLOPs of the same train step lowered for one CPU device at `batch` pairs with XLA's
    convolutions (the GPU's choice; the CPU's Winograd kernels would count fewer): XLA's HLO
    cost analysis of the lowered program, no compile."""
    import dataclasses

    import jax

    from o2a_jax import tpu_compile as tc

    cfg = dataclasses.replace(cfg, model=cfg.model.replace(conv_impl="xla"))
    lowered, _ = tc.train_step_program(cfg, jax.devices("cpu")[:1], batch)
    return cost_figures(lowered)[0]


def worker(spec: dict) -> dict:
    """One compile: spec = {gpu, config, batch, overrides}."""
    import jax

    from o2a_jax import tpu_compile as tc
    from o2a_jax.config import apply_overrides
    from o2a_jax.experiment import load_experiment

    cfg = apply_overrides(load_experiment(spec["config"])[1], spec.get("overrides", []))
    gpu = GPUS[spec["gpu"]]
    devices = gpu_devices(gpu)
    start = time.perf_counter()
    lowered, _ = tc.train_step_program(cfg, devices, spec["batch"])
    lower_s = time.perf_counter() - start
    start = time.perf_counter()
    compiled = lowered.compile()
    compile_s = time.perf_counter() - start
    out = memory_figures(compiled)
    optimized = compiled.as_text()
    flops, traffic = step_flops(cfg, spec["batch"]), tc.hlo_traffic(optimized).hbm_bytes
    out.update(
        device_kind=devices[0].device_kind,
        flops=flops,
        hbm_bytes=traffic,
        **roofline(flops, traffic, gpu.peak, spec["batch"], out["peak_bytes"], gpu.memory_bytes),
        memory_gib=gpu.memory_bytes / GIB,
        lower_seconds=lower_s,
        compile_seconds=compile_s,
        custom_calls=optimized.count('custom_call_target="__cudnn'),
        jax=jax.__version__,
    )
    return out


def _run(spec: dict, timeout: int) -> dict:
    env = dict(os.environ, JAX_SKIP_CUDA_CONSTRAINTS_CHECK="1", CUDA_VISIBLE_DEVICES="-1")
    env["JAX_PLATFORMS"] = "cpu,cuda"  # the CUDA compiler without a device, whatever the host
    # Without a device the Triton GEMM emitter cannot pick tile sizes for the attention
    # projections ("Couldn't find output tile sizes that satisfy hlo: dot"): cuBLAS GEMMs instead.
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_gpu_enable_triton_gemm=false").strip()
    return common.run_worker(__file__, spec, env, timeout)


def _table(rows: list[dict]) -> None:
    print(
        f"{'gpu':5s} {'config':6s} {'batch':>5s} {'args':>6s} {'temp':>6s} {'peak':>6s} "
        f"{'mem':>5s} {'fits':>4s} {'TFLOP':>7s} {'HBM GB':>7s} {'flop ms':>8s} {'mem ms':>8s} "
        f"{'pairs/s':>8s} {'cudnn':>5s} {'compile s':>9s}"
    )
    for r in rows:
        head = f"{r['gpu']:5s} {r['config']:6s} {r['batch']:5d}"
        if "error" in r:
            print(f"{head} error: {r['error']}")
            continue
        print(
            f"{head} {r['argument_bytes'] / GIB:6.2f} {r['temp_bytes'] / GIB:6.2f} "
            f"{r['peak_gib']:6.2f} {r['memory_gib']:5.1f} {'yes' if r['fits'] else 'NO':>4s} "
            f"{r['flops'] / 1e12:7.3f} {r['hbm_bytes'] / 1e9:7.2f} "
            f"{1e3 * r['flop_seconds']:8.2f} {1e3 * r['memory_seconds']:8.2f} "
            f"{r['pairs_per_s']:8.1f} {r['custom_calls']:5d} {r['compile_seconds']:9.1f}"
        )
    print("GiB per GPU: the GPU compiler's memory_analysis(); FLOPs per step: HLO cost analysis")
    print("of the same step lowered for one CPU device with XLA convolutions; HBM GB: operands")
    print("and outputs of the GPU program's optimized HLO (o2a_jax.tpu_compile.hlo_traffic);")
    common.print_peaks((gpu.name, gpu.memory_bytes, gpu.peak) for gpu in GPUS.values())


def main() -> int:
    p = common.compile_parser(__doc__, quick="tiny at batch 4", batches="12", timeout=3 * 3600)
    p.add_argument("--gpu", default="h100", choices=sorted(GPUS))
    args = p.parse_args()
    if common.dispatch_worker(args, worker):
        return 0
    if args.quick:
        args.config, args.batches = "tiny", "4"
    print(json.dumps(common.machine(with_jax=False, device="none (GPU compile only)")))
    rows = []
    for batch in (int(b) for b in args.batches.split(",")):
        spec = {"gpu": args.gpu, "config": args.config, "batch": batch, "overrides": args.set}
        row = _run(spec, args.timeout)
        rows.append(row)
        print(json.dumps(row))
        sys.stdout.flush()
    print()
    _table(rows)
    return 0 if all("error" not in r for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
