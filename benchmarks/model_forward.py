"""Full-size One2Any forward on CPU: compile time, latency (wall and CPU), throughput, GFLOP/s.

    python benchmarks/model_forward.py            # batch 1 and 4, float32 and bfloat16
    python benchmarks/model_forward.py --quick    # batch 1, float32 only
    python benchmarks/model_forward.py --quiet-wait 60   # wait for a quiet machine before calls
    python benchmarks/model_forward.py --torch    # float32 side by side with eager torch

Random weights (host_init: no init compilation), 192 x 192 inputs, `train=False`, the whole
forward (query_rgb, ref_cond -> pred_nocs) under one `jax.jit`. Inputs and weights are placed on
the device before timing; each timed call ends with `block_until_ready`, so a latency is the
compiled forward alone (no host->device transfer, no tracing). FLOPs per image: 279.68 GFLOPs
(torch FlopCounterMode, convolutions and matmuls only; torch_baseline.md). bfloat16 rows compute
in bfloat16 (float32 accumulation, as `One2Any` documents) and, unless --f32-weights, also store
the weights in bfloat16 (`param_dtype`), so no per-call weight cast. Weights are in the
out-major inference layout that eval.py and PoseEstimator use (o2a_jax.inference.layout,
transposed once at load, inside "host init + transfer"); `--kernel-layout params` times the
training ("params", Flax) layout instead, and with --torch `--kernel-layout both` times both
layouts side by side with torch.

Torch: by default the torch numbers are QUOTED from benchmarks/torch_baseline.md
(official PyTorch One2Any, fp32 eager, 2 threads: 2787 ms at batch 1, 8386 ms at batch 4),
measured on an Intel Xeon with AVX-512/AMX, not here. `--torch` instead times the baseline side
by side on this machine: o2a_jax/parity/torch_model.py, an eager-torch port of the official
forward that is first checked against the official parity fixture (every array within 1e-4),
gets the same random sd15 weights and inputs as the JAX model (outputs compared), and runs
alternately with it, float32, `--torch-threads` threads (default: all cores, as the baseline).

The machine is shared, so every timed call also records its CPU time (getrusage, all threads of
this process) and the CPU time other processes used meanwhile (/proc/stat busy time minus ours,
in cores). XLA flags: whatever XLA_FLAGS holds when this starts (none needed; printed).
Like train.py and eval.py it first re-executes itself with glibc's huge-page tunable
(o2a_jax.host_memory; ~15 % faster here at batch 1, 0-25 % at batch 4); `O2A_HUGE_PAGES=0`
times the process without it, and `--huge-pages-ab ROUNDS` runs both settings interleaved in
child processes and tabulates.
Prints a table, the machine, then one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import resource
import statistics
import subprocess
import sys
import time

import common
import jax
import numpy as np
from common import machine_busy_s

from o2a_jax import host_memory
from o2a_jax.inference.layout import to_inference_layout
from o2a_jax.models.config import sd15
from o2a_jax.models.one2any import One2Any
from o2a_jax.models.structure import host_init

GFLOPS_PER_IMAGE = 279.68
TORCH_MS = {1: 2787.0, 4: 8386.0}
TORCH_SIZE = 192
TARGET_RATIO = 0.7
QUIET_CORES = 0.05


def _own_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _others_cores(seconds: float) -> float:
    """Mean number of cores other processes keep busy over `seconds` of sleeping."""
    b0 = machine_busy_s()
    time.sleep(seconds)
    return (machine_busy_s() - b0) / seconds


def wait_for_quiet(max_wait_s: float) -> tuple[float, bool]:
    """Sleep until others use < QUIET_CORES cores for two 1 s windows, at most `max_wait_s`.

    Returns (seconds waited, whether the quiet windows were seen before the limit).
    """
    t0 = time.perf_counter()
    calm = 0
    while calm < 2 and time.perf_counter() - t0 < max_wait_s:
        calm = calm + 1 if _others_cores(1.0) < QUIET_CORES else 0
    return time.perf_counter() - t0, calm >= 2


def device_variables(host: dict, cfg, layout: str) -> dict:
    """host_init numpy variables on the device, in the "inference" (out-major kernels) or
    "params" (Flax) layout; each kernel is copied to the device once."""
    if layout == "inference":
        host = to_inference_layout(host, cfg)
    return jax.device_put(host)


def timed_call(compiled, *args) -> dict:
    """One call: wall s, own CPU s, and cores used by other processes during it."""
    b0, c0, t0 = machine_busy_s(), _own_cpu_s(), time.perf_counter()
    compiled(*args).block_until_ready()
    wall, own = time.perf_counter() - t0, _own_cpu_s() - c0
    others = max(machine_busy_s() - b0 - own, 0.0)
    return {"wall_s": wall, "cpu_s": own, "others_cores": others / wall}


def bench(
    model: One2Any, variables, batch: int, size: int, repeats: int, quiet_wait_s: float
) -> dict:
    rng = np.random.default_rng(0)
    q = jax.device_put(rng.uniform(size=(batch, size, size, 3)).astype(np.float32))
    r = jax.device_put(rng.uniform(size=(batch, size, size, 7)).astype(np.float32))
    fn = jax.jit(lambda v, q, r: model.apply(v, q, r, train=False)["pred_nocs"])
    t0 = time.perf_counter()
    compiled = fn.lower(variables, q, r).compile()
    compile_s = time.perf_counter() - t0
    compiled(variables, q, r).block_until_ready()  # warm-up
    calls, waited, quiet = [], 0.0, 0
    for _ in range(repeats):
        if quiet_wait_s > 0:
            w, ok = wait_for_quiet(quiet_wait_s)
            waited, quiet = waited + w, quiet + ok
        calls.append(timed_call(compiled, variables, q, r))
    walls = [c["wall_s"] for c in calls]
    cpus = [c["cpu_s"] for c in calls]
    med = statistics.median(walls)
    row = {
        "batch": batch,
        "compile_s": round(compile_s, 2),
        "median_ms": round(1e3 * med, 1),
        "min_ms": round(1e3 * min(walls), 1),
        "max_ms": round(1e3 * max(walls), 1),
        "cpu_median_ms": round(1e3 * statistics.median(cpus), 1),
        "cpu_min_ms": round(1e3 * min(cpus), 1),
        "others_cores_median": round(statistics.median(c["others_cores"] for c in calls), 2),
        "quiet_wait_s": round(waited, 1),
        "calls_after_quiet_window": quiet,
        "images_per_s": round(batch / med, 3),
        "gflops_per_s": round(GFLOPS_PER_IMAGE * batch / med, 1),
        "wall_ms_all": [round(1e3 * w, 1) for w in walls],
    }
    if batch in TORCH_MS and size == TORCH_SIZE:
        row["torch_ms"] = TORCH_MS[batch]
        row["ratio_to_torch"] = round(1e3 * med / TORCH_MS[batch], 3)
        row["ratio_to_torch_min"] = round(1e3 * min(walls) / TORCH_MS[batch], 3)
    return row


def cpu_isa() -> list[str]:
    """The AVX-512 / AMX feature flags of /proc/cpuinfo (what XLA:CPU can use)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return sorted(
                        v for v in line.split(":", 1)[1].split() if v.startswith(("avx512", "amx"))
                    )
    except OSError:
        pass
    return []


def machine_info() -> dict:
    return common.machine(
        cpu_isa=cpu_isa(),
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        host_memory=host_memory.describe(),
    )


def print_table(rows: list[dict]) -> None:
    head = (
        "| dtype | weights | batch | compile s | median ms | min-max ms | CPU ms (median) "
        "| others' cores | images/s | GFLOP/s | x torch (median) |"
    )
    print(head)
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        ratio = f"{r['ratio_to_torch']:.3f}" if "ratio_to_torch" in r else "-"
        print(
            f"| {r['dtype']} | {r['weights']} | {r['batch']} | {r['compile_s']:.1f} | "
            f"{r['median_ms']:.0f} | {r['min_ms']:.0f}-{r['max_ms']:.0f} | "
            f"{r['cpu_median_ms']:.0f} | {r['others_cores_median']:.2f} | "
            f"{r['images_per_s']:.3f} | {r['gflops_per_s']:.1f} | {ratio} |"
        )


SETTING_FIELDS = ("host_memory", "load_avg_before", "load_avg_after")


def huge_pages_ab(args: argparse.Namespace) -> None:
    """Alternate child runs of this script with the huge-page tunable on and off (O2A_HUGE_PAGES),
    the tunable being a process start-up setting; print one row per child result."""
    child = [sys.executable, __file__, "--repeats", str(args.repeats), "--size", str(args.size)]
    child += ["--batches", *map(str, args.batches), "--dtypes", *args.dtypes]
    base = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
    rows, machine = [], None
    for round_index in range(args.huge_pages_ab):
        for setting in ("1", "0"):
            out = subprocess.run(
                child, env={**base, "O2A_HUGE_PAGES": setting}, capture_output=True, text=True
            )
            if out.returncode != 0:
                raise RuntimeError(f"child run failed ({out.returncode}):\n{out.stderr[-2000:]}")
            result = json.loads(out.stdout.strip().splitlines()[-1])
            machine = machine or {  # per-child fields (load, huge-page state) stay in the rows
                k: v for k, v in result["machine"].items() if k not in SETTING_FIELDS
            }
            for r in result["results"]:
                rows.append({"round": round_index, "huge_pages": setting == "1", **r})
                rows[-1].update({k: result["machine"][k] for k in SETTING_FIELDS})
                print(
                    f"round {round_index} huge pages {'on ' if setting == '1' else 'off'} "
                    f"{r['dtype']} b{r['batch']}: median {r['median_ms']:.0f} ms "
                    f"(x torch {r.get('ratio_to_torch', float('nan')):.3f}), "
                    f"CPU {r['cpu_median_ms']:.0f} ms, others {r['others_cores_median']:.2f}",
                    flush=True,
                )
    for k, v in (machine or {}).items():
        print(f"{k}: {v}")
    summary = {"benchmark": "model_forward_huge_pages_ab", "machine": machine, "results": rows}
    print(json.dumps(summary))


FIXTURE_DIR = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "parity_tiny_a")


class _Ready:
    """Wraps a finished eager-torch result for `timed_call` (which calls block_until_ready)."""

    def __init__(self, out):
        self.out = out

    def block_until_ready(self):
        return self.out


def _torch_forward(torch, port, query_nchw, ref_nchw):
    with torch.inference_mode():
        return port.forward(query_nchw, ref_nchw)["pred_nocs_preclip"]


def torch_side_by_side(args: argparse.Namespace) -> None:
    """float32 forward of this project and of the eager-torch port (o2a_jax/parity/torch_model.py)
    on the same weights and inputs in this process, calls alternated; one row per batch.

    The port is first checked against the official parity fixture (`--fixture`); then both
    models get the same random sd15 weights (host_init, written to the torch layout by
    o2a_jax.convert) and the same inputs, and their pred_nocs_preclip outputs are compared.
    Each round runs each side (torch, JAX, with `--kernel-layout both` JAX in both layouts)
    twice, the order reversing between rounds, and times
    the second call of each: a call right after the other framework's was slower (JAX at
    batch 4: 7236-10005 ms after a torch call, 6561-7776 ms after its own), which is not how
    either runs alone.
    """
    try:
        import torch
    except ImportError:
        raise SystemExit(
            "--torch needs PyTorch: pip install -e '.[torch]' (the CPU build torch==2.13.0)"
        ) from None
    from o2a_jax.convert.torch_layout import flax_to_torch_state_dict
    from o2a_jax.parity.torch_model import TorchOne2Any, check_against_fixture

    torch.set_num_threads(args.torch_threads)
    fixture_err = check_against_fixture(args.fixture)
    print(
        "torch port vs official fixture, max abs: "
        + ", ".join(f"{k} {v:.1e}" for k, v in fixture_err.items()),
        flush=True,
    )
    cfg = sd15(dtype="float32", param_dtype="float32")
    host = host_init(cfg, seed=0)
    sd = flax_to_torch_state_dict(host, cfg)
    port = TorchOne2Any(cfg, sd)
    layouts = ["inference", "params"] if args.kernel_layout == "both" else [args.kernel_layout]
    # side name -> device variables; "jax" is the first layout, "jax_params" the second
    jax_sides = {
        ("jax" if i == 0 else "jax_params"): device_variables(host, cfg, layout)
        for i, layout in enumerate(layouts)
    }
    del host
    model = One2Any(cfg)
    fn = jax.jit(lambda v, q, r: model.apply(v, q, r, train=False)["pred_nocs_preclip"])
    rows = []
    for b in args.batches:
        rng = np.random.default_rng(0)
        q_np = rng.uniform(size=(b, args.size, args.size, 3)).astype(np.float32)
        r_np = rng.uniform(size=(b, args.size, args.size, 7)).astype(np.float32)
        q, r = jax.device_put(q_np), jax.device_put(r_np)
        q_t = torch.from_numpy(q_np.transpose(0, 3, 1, 2).copy())
        r_t = torch.from_numpy(r_np.transpose(0, 3, 1, 2).copy())
        t0 = time.perf_counter()
        compiled = {k: fn.lower(v, q, r).compile() for k, v in jax_sides.items()}
        compile_s = (time.perf_counter() - t0) / len(compiled)

        torch_call = functools.partial(_torch_forward, torch, port, q_t, r_t)

        ours = np.asarray(compiled["jax"](jax_sides["jax"], q, r))
        layout_diff = {
            k: float(np.abs(np.asarray(compiled[k](v, q, r)) - ours).max())
            for k, v in jax_sides.items()
            if k != "jax"
        }
        theirs = torch_call().numpy().transpose(0, 2, 3, 1)
        torch_call()  # second warm-up, as torch_baseline.md
        diff = float(np.abs(ours - theirs).max())
        rel = float(np.linalg.norm(ours - theirs) / max(np.linalg.norm(theirs), 1e-30))
        run = {k: functools.partial(timed_call, compiled[k], v, q, r) for k, v in jax_sides.items()}
        run["torch"] = functools.partial(timed_call, lambda call=torch_call: _Ready(call()))
        calls = {k: [] for k in run}
        sides = ["torch", *jax_sides]
        for i in range(args.repeats):
            for side in sides if i % 2 == 0 else sides[::-1]:
                run[side]()  # settle: the first call after the other framework's is slower
                calls[side].append(run[side]())
        med = {k: statistics.median(c["wall_s"] for c in v) for k, v in calls.items()}
        row = {
            "batch": b,
            "kernel_layout": layouts[0],
            "jax_compile_s": round(compile_s, 1),
            "jax_median_ms": round(1e3 * med["jax"], 1),
            "torch_median_ms": round(1e3 * med["torch"], 1),
            "ratio_jax_to_torch": round(med["jax"] / med["torch"], 3),
            # per round (the two calls ~10 s apart): robust to the machine's drift between rounds
            "ratio_per_round_median": round(
                statistics.median(
                    j["wall_s"] / t["wall_s"]
                    for j, t in zip(calls["jax"], calls["torch"], strict=True)
                ),
                3,
            ),
            "jax_cpu_median_ms": round(
                1e3 * statistics.median(c["cpu_s"] for c in calls["jax"]), 1
            ),
            "torch_cpu_median_ms": round(
                1e3 * statistics.median(c["cpu_s"] for c in calls["torch"]), 1
            ),
            "others_cores_median": round(
                statistics.median(c["others_cores"] for v in calls.values() for c in v), 2
            ),
            "jax_wall_ms_all": [round(1e3 * c["wall_s"], 1) for c in calls["jax"]],
            "torch_wall_ms_all": [round(1e3 * c["wall_s"], 1) for c in calls["torch"]],
            "preclip_max_abs_diff": diff,
            "preclip_rel_l2_diff": rel,
        }
        if "jax_params" in calls:
            params_calls = calls["jax_params"]
            row["jax_params_median_ms"] = round(1e3 * med["jax_params"], 1)
            row["ratio_jax_params_to_torch"] = round(med["jax_params"] / med["torch"], 3)
            row["ratio_jax_params_per_round_median"] = round(
                statistics.median(
                    j["wall_s"] / t["wall_s"]
                    for j, t in zip(params_calls, calls["torch"], strict=True)
                ),
                3,
            )
            row["jax_params_wall_ms_all"] = [round(1e3 * c["wall_s"], 1) for c in params_calls]
            row["params_vs_inference_layout_max_abs_diff"] = layout_diff["jax_params"]
        if b in TORCH_MS and args.size == TORCH_SIZE:
            row["torch_baseline_md_ms"] = TORCH_MS[b]
            row["ratio_jax_to_torch_baseline_md"] = round(1e3 * med["jax"] / TORCH_MS[b], 3)
        rows.append(row)
        print(
            f"b{b}: jax {row['jax_median_ms']:.0f} ms, torch {row['torch_median_ms']:.0f} ms, "
            f"jax / torch {row['ratio_jax_to_torch']:.3f} (per round "
            f"{row['ratio_per_round_median']:.3f}); outputs max abs diff {diff:.1e} "
            f"(rel L2 {rel:.1e})",
            flush=True,
        )
        if "jax_params" in calls:
            print(
                f"b{b}: jax with params-layout kernels {row['jax_params_median_ms']:.0f} ms, "
                f"jax / torch {row['ratio_jax_params_to_torch']:.3f} (per round "
                f"{row['ratio_jax_params_per_round_median']:.3f}); vs inference layout max abs "
                f"diff {layout_diff['jax_params']:.1e}",
                flush=True,
            )
    machine = machine_info()
    machine["torch"] = torch.__version__
    machine["torch_threads"] = torch.get_num_threads()
    machine["kernel_layout"] = layouts[0]
    print()
    print("| batch | JAX median ms | torch median ms | JAX / torch | per-round JAX / torch "
          "| JAX CPU ms | torch CPU ms | others' cores | JAX / torch_baseline.md |")  # fmt: skip
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        quoted = r.get("ratio_jax_to_torch_baseline_md")
        print(
            f"| {r['batch']} | {r['jax_median_ms']:.0f} | {r['torch_median_ms']:.0f} | "
            f"{r['ratio_jax_to_torch']:.3f} | {r['ratio_per_round_median']:.3f} | "
            f"{r['jax_cpu_median_ms']:.0f} | "
            f"{r['torch_cpu_median_ms']:.0f} | {r['others_cores_median']:.2f} | "
            f"{'-' if quoted is None else f'{quoted:.3f}'} |"
        )
    print()
    for k, v in machine.items():
        print(f"{k}: {v}")
    print(
        "torch = o2a_jax/parity/torch_model.py (eager port of the official forward, checked "
        f"against {os.path.normpath(args.fixture)}); target: JAX <= {TARGET_RATIO} x torch"
    )
    summary = {
        "benchmark": "model_forward_torch_side_by_side",
        "fixture_max_abs": fixture_err,
        "target_ratio": TARGET_RATIO,
        "machine": machine,
        "results": rows,
    }
    print(json.dumps(summary))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="batch 1, float32 only")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 4])
    p.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--size", type=int, default=192)
    p.add_argument(
        "--f32-weights",
        action="store_true",
        help="bfloat16 rows keep float32 weights (cast inside the jit) instead of bfloat16 ones",
    )
    p.add_argument(
        "--quiet-wait",
        type=float,
        default=0.0,
        help="before each timed call wait up to this many s for other processes to go quiet",
    )
    p.add_argument(
        "--huge-pages-ab",
        type=int,
        default=0,
        metavar="ROUNDS",
        help="instead: run this benchmark ROUNDS times each with and without the huge-page "
        "tunable (o2a_jax.host_memory), interleaved, each in its own process, and tabulate",
    )
    p.add_argument(
        "--torch",
        action="store_true",
        help="instead: float32 side by side with the eager-torch port (needs the torch extra)",
    )
    p.add_argument(
        "--kernel-layout",
        choices=("inference", "params", "both"),
        default="inference",
        help="JAX weights in the out-major inference layout (default, as eval.py), the Flax "
        "params layout, or (with --torch) both, side by side",
    )
    p.add_argument("--torch-threads", type=int, default=os.cpu_count())
    p.add_argument("--fixture", default=FIXTURE_DIR)
    args = p.parse_args()
    if args.torch:
        torch_side_by_side(args)
        return
    if args.huge_pages_ab:
        huge_pages_ab(args)
        return
    if args.repeats < 1:
        raise ValueError(f"--repeats: expected >= 1, got {args.repeats}")
    if args.kernel_layout == "both":
        raise SystemExit("--kernel-layout both: only with --torch")
    batches, dtypes = ([1], ["float32"]) if args.quick else (args.batches, args.dtypes)
    load_before = os.getloadavg()
    rows, n_params, init_s = [], 0, 0.0
    for dtype in dtypes:
        storage = "float32" if dtype == "float32" or args.f32_weights else dtype
        cfg = sd15(dtype=dtype, param_dtype=storage)
        t0 = time.perf_counter()
        variables = device_variables(host_init(cfg, seed=0), cfg, args.kernel_layout)
        init_s = time.perf_counter() - t0
        n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(variables))
        n_params -= sum(int(np.prod(x.shape)) for x in jax.tree.leaves(variables["batch_stats"]))
        model = One2Any(cfg)
        for b in batches:
            row = bench(model, variables, b, args.size, args.repeats, args.quiet_wait)
            rows.append({"dtype": dtype, "weights": storage, **row})
            print(
                f"{dtype:>9} b{b}: median {row['median_ms']:.0f} ms, CPU {row['cpu_median_ms']:.0f}"
                f" ms, others {row['others_cores_median']:.2f} cores",
                flush=True,
            )
        del variables
    machine = machine_info()
    machine["load_avg_before"] = [round(v, 2) for v in load_before]
    machine["load_avg_after"] = [round(v, 2) for v in os.getloadavg()]
    print()
    print_table(rows)
    print()
    for k, v in machine.items():
        print(f"{k}: {v}")
    print(
        f"sd15 params: {n_params:,}; host init + transfer {init_s:.1f} s; size {args.size}; "
        f"kernel layout: {args.kernel_layout}"
    )
    print(
        "torch ms are quoted from torch_baseline.md (measured on an Intel Xeon, not here; "
        "--torch times torch side by side); "
        f"target: float32 median <= {TARGET_RATIO} x torch"
    )
    print(
        json.dumps(
            {
                "benchmark": "model_forward",
                "torch_source": "torch_baseline.md (quoted, other machine)",
                "target_ratio": TARGET_RATIO,
                "machine": machine,
                "results": rows,
            }
        )
    )


if __name__ == "__main__":
    common.run_cpu_benchmark(main)
