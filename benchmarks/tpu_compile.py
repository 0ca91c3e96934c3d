"""Compile-only TPU figures: the train step and the eval step compiled for named topologies.

Runs on a host without any TPU (libtpu from the `tpu` extra; o2a_jax.tpu_compile). For each
topology, config, program and per-chip batch it compiles (never runs) and prints per chip:
argument / temporary / peak GiB against the chip's HBM, FLOPs and bytes accessed per step, the
roofline step time max(FLOPs / peak, bytes / bandwidth) with the chip's published figures
(printed in the table), the implied pairs/s per chip, compile seconds; then the largest per-chip
batch that fits, and one JSON line. `--conv-impls auto,cpu_tuned` adds the same program with the
CPU algorithms forced, to show what the policy saves on a TPU.

usage:
  python benchmarks/tpu_compile.py --quick                     # tiny on v5e:2x2
  python benchmarks/tpu_compile.py --config sd15 --topologies v5e:2x4 --programs train \\
      --batches 12,24
  python benchmarks/tpu_compile.py --config sd15 --topologies v5e:1x1 --programs forward \\
      --batches 4 --conv-impls auto,cpu_tuned
Compiles take minutes (sd15 train step: ~30 min on one core): the persistent compilation cache
(`--cache-dir`) makes a rerun fast. Each row runs in its own subprocess (a compile that runs
out of host memory loses one row, not the table).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

import common

REPO = Path(__file__).resolve().parents[1]


def worker(spec: dict) -> dict:
    """One compile: spec = {topology, config, program, batch, conv_impl, overrides}."""
    sys.path.insert(0, str(REPO))
    import dataclasses

    import jax

    from o2a_jax import tpu_compile as tc
    from o2a_jax.config import apply_overrides
    from o2a_jax.experiment import load_experiment
    from o2a_jax.hardware import tpu_generation

    jax.config.update("jax_compilation_cache_dir", spec["cache_dir"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    cfg = apply_overrides(load_experiment(spec["config"])[1], spec.get("overrides", []))
    cfg = dataclasses.replace(cfg, model=cfg.model.replace(conv_impl=spec["conv_impl"]))
    devices = tc.tpu_devices(spec["topology"])
    chip = tpu_generation(spec["topology"])
    start = time.perf_counter()
    if spec["program"] == "train":
        lowered, _ = tc.train_step_program(cfg, devices, spec["batch"])
    elif spec["program"] == "eval":
        lowered = tc.eval_program(cfg, devices, spec["batch"])
    else:  # the model forward alone, one chip
        lowered = tc.forward_program(cfg, devices, spec["batch"])
    lower_s = time.perf_counter() - start
    text = lowered.as_text()
    compiled, out = tc.compile_and_analyse(lowered, chip, spec["batch"])
    optimized = compiled.as_text()
    traffic = tc.hlo_traffic(optimized)
    out.update(
        hbm_bytes_hlo=traffic.hbm_bytes,
        on_chip_bytes_hlo=traffic.on_chip_bytes,
        hbm_memory_seconds=traffic.hbm_bytes / chip.hbm_bytes_per_s,
        hbm_bytes_by_kind={k: hbm for k, (hbm, _) in traffic.by_kind.items()},
    )
    if spec.get("dump_hlo"):
        name = "_".join(
            str(spec[k]) for k in ("topology", "config", "program", "conv_impl", "batch")
        ).replace(":", "-")
        folder = Path(spec["dump_hlo"])
        folder.mkdir(parents=True, exist_ok=True)
        (folder / f"{name}.hlo.txt").write_text(optimized)
    out.update(
        lower_seconds=lower_s,
        convolutions=tc.count_ops(text, "convolution"),
        model_convolutions=tc.model_convolutions(cfg),
        chips=len(devices) if spec["program"] != "forward" else 1,
    )
    return out


def _run(spec: dict, timeout: int) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", ALLOW_MULTIPLE_LIBTPU_LOAD="1")
    return common.run_worker(__file__, spec, env, timeout)


def _machine() -> dict:
    try:
        from importlib.metadata import version

        import libtpu  # noqa: F401

        libtpu_version = version("libtpu")
    except ImportError:
        libtpu_version = None
    return common.machine(device="none (TPU compile only)", libtpu=libtpu_version)


def _table(rows: list[dict]) -> None:
    from o2a_jax.hardware import GIB, TPU_GENERATIONS

    print(
        f"{'topology':10s} {'config':6s} {'program':7s} {'conv':9s} {'b/chip':>6s} "
        f"{'args':>6s} {'temp':>6s} {'peak':>6s} {'HBM':>4s} {'fits':>4s} {'TFLOP':>7s} "
        f"{'GB acc':>7s} {'flop ms':>8s} {'mem ms':>8s} {'mem/flop':>8s} {'pairs/s':>8s} "
        f"{'HBM GB':>7s} {'hbm/flop':>8s} {'convs':>9s} {'compile s':>9s}"
    )
    for r in rows:
        head = (
            f"{r['topology']:10s} {r['config']:6s} {r['program']:7s} {r['conv_impl']:9s} "
            f"{r['batch']:6d}"
        )
        if "error" in r:
            print(f"{head} error: {r['error']}")
            continue
        print(
            f"{head} {r['argument_bytes'] / GIB:6.2f} {r['temp_bytes'] / GIB:6.2f} "
            f"{r['peak_gib']:6.2f} {r['hbm_gib']:4.0f} {'yes' if r['fits'] else 'NO':>4s} "
            f"{r['flops'] / 1e12:7.3f} {r['bytes_accessed'] / 1e9:7.2f} "
            f"{1e3 * r['flop_seconds']:8.2f} {1e3 * r['memory_seconds']:8.2f} "
            f"{r['memory_seconds'] / max(r['flop_seconds'], 1e-30):8.1f} "
            f"{r['pairs_per_s']:8.1f} {r['hbm_bytes_hlo'] / 1e9:7.2f} "
            f"{r['hbm_memory_seconds'] / max(r['flop_seconds'], 1e-30):8.1f} "
            f"{r['convolutions']:4d}/{r['model_convolutions']:<4d} {r['compile_seconds']:9.1f}"
        )
    print("GiB per chip; FLOPs and bytes per chip per step (TPU compiler's cost analysis);")
    print(
        "HBM GB: the optimized HLO's operands and outputs in HBM only (o2a_jax.tpu_compile."
        "hlo_traffic, an estimate);\n  'GB acc' also counts on-chip (VMEM) accesses"
    )
    common.print_peaks((chip.name, chip.hbm_bytes, chip) for chip in TPU_GENERATIONS.values())


def main() -> int:
    p = common.compile_parser(
        __doc__, quick="tiny on v5e:2x2, train + eval", batches="12,24", timeout=4 * 3600
    )
    p.add_argument("--topologies", default="v5e:2x4", help="comma list, e.g. v5e:2x4,v4:2x2x1")
    p.add_argument("--programs", default="train,eval", help="comma list of train,eval,forward")
    p.add_argument("--conv-impls", default="auto", help="comma list of auto,xla,cpu_tuned")
    p.add_argument(
        "--cache-dir",
        default=str(Path(tempfile.gettempdir()) / "o2a_tpu_compile_cache"),
        help="persistent compilation cache",
    )
    p.add_argument("--dump-hlo", default=None, help="folder for each program's optimized HLO")
    args = p.parse_args()
    if common.dispatch_worker(args, worker):
        return 0
    if args.quick:
        args.config, args.topologies, args.batches = "tiny", "v5e:2x2", "8"
    rows = []
    for topology in args.topologies.split(","):
        for program in args.programs.split(","):
            for conv_impl in args.conv_impls.split(","):
                for batch in (int(b) for b in args.batches.split(",")):
                    spec = {
                        "topology": topology,
                        "config": args.config,
                        "program": program,
                        "batch": batch,
                        "conv_impl": conv_impl,
                        "overrides": args.set,
                        "cache_dir": args.cache_dir,
                        "dump_hlo": args.dump_hlo,
                    }
                    row = _run(spec, args.timeout)
                    rows.append(row)
                    shown = {k: v for k, v in row.items() if k not in ("cache_dir", "dump_hlo")}
                    print(json.dumps(shown))
                    sys.stdout.flush()
    print()
    _table(rows)
    largest = {}
    for r in rows:
        if r.get("fits"):
            key = f"{r['topology']}/{r['program']}/{r['conv_impl']}"
            largest[key] = max(largest.get(key, 0), r["batch"])
    print("largest per-chip batch that fits (of those tried):", largest or "none")
    machine = _machine()
    print("machine:", machine)
    keep = (
        "topology", "config", "program", "conv_impl", "batch", "peak_gib", "hbm_gib", "fits",
        "argument_bytes", "temp_bytes", "flops", "bytes_accessed", "flop_seconds",
        "memory_seconds", "roofline_seconds", "pairs_per_s", "hbm_bytes_hlo",
        "on_chip_bytes_hlo", "hbm_memory_seconds", "convolutions", "model_convolutions",
        "compile_seconds", "error",
    )  # fmt: skip
    summary = [{k: r[k] for k in keep if k in r} for r in rows]
    print(
        json.dumps(
            {
                "benchmark": "tpu_compile",
                "machine": machine,
                "rows": summary,
                "largest_fitting_batch": largest,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
