"""What every benchmark reports about the machine it ran on, under one key schema.

`machine(**extra)` -> {"platform", "cpu_model", "cpu_count", "python", "numpy", "jax", "device",
"load_avg"} plus the benchmark's own `extra` fields (host_memory, xla_flags, ...). `device` is
the first JAX device unless given (e.g. "none (TPU compile only)"); `with_jax=False` leaves jax
out (a benchmark that never imports it reports "jax": None, "device": None). `cpu_model()` and
`machine_busy_s()` (CPU seconds of all processes since boot, to tell a loaded host) serve the
benchmarks that time CPU work; `run_cpu_benchmark(main)` is their script entry. Benchmarks
import it as `common` (their folder is sys.path[0]).

The compile benchmarks (tpu_compile, gpu_compile) and train_step share the rest: one row per
subprocess (`run_worker`, the script's `--worker` flag: `dispatch_worker`), the compile CLI
(`compile_parser`) and the legend of the devices' published figures (`print_peaks`).
train_step and train_loop build and time the train step the same way: `experiment`,
`train_setup`, `first_step`, `fixed_batch_seconds`; the data benchmarks write shards of
`cycled(synthetic_records(...), count)`. Importing it chooses JAX's platforms where the user
did not (o2a_jax.platforms: no TPU runtime probe on a host without a TPU), as the commands do.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from o2a_jax import host_memory
from o2a_jax.platforms import choose_quiet_platforms

choose_quiet_platforms()


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), else platform.processor()."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def machine_busy_s() -> float:
    """CPU seconds spent busy by all processes since boot (/proc/stat: all but idle, iowait)."""
    with open("/proc/stat") as f:
        fields = [int(v) for v in f.readline().split()[1:]]
    return (sum(fields[:8]) - fields[3] - fields[4]) / os.sysconf("SC_CLK_TCK")


def machine(*, with_jax: bool = True, device: str | None = None, **extra: Any) -> dict:
    """The machine description of the module docstring, `extra` fields last."""
    jax_version, first_device = None, device
    if with_jax:
        import jax

        jax_version = jax.__version__
        if first_device is None:
            first_device = str(jax.devices()[0])
    out = {
        "platform": platform.platform(),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "jax": jax_version,
        "device": first_device,
        "load_avg": [round(v, 2) for v in os.getloadavg()],
    }
    out.update(extra)
    return out


REPO = Path(__file__).resolve().parents[1]


def run_cpu_benchmark(main: Callable[[], int | None]) -> NoReturn:
    """Exit with `main()`'s status (None: 0), run as a CPU benchmark's script: JAX on the CPU
    unless JAX_PLATFORMS says otherwise (no TPU probe where libtpu is installed), after one
    re-exec with transparent huge pages (before any XLA buffer exists)."""
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    host_memory.reexec_with_huge_pages()
    sys.exit(main())


def run_worker(script: str, spec: dict, env: dict, timeout: int) -> dict:
    """`python script --worker JSON(spec)` in the repository root under `env`: `{**spec, **its
    last stdout line (JSON)}`, or `{**spec, "error": ...}` on a timeout or a failure (the last
    stderr line naming an Error, else its last line), so a failed row does not end the table."""
    cmd = [sys.executable, script, "--worker", json.dumps(spec)]
    try:
        res = subprocess.run(
            cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=timeout
        )
    except subprocess.TimeoutExpired:
        return {**spec, "error": f"timeout after {timeout} s"}
    if res.returncode != 0:
        lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
        errors = [ln for ln in lines if "Error" in ln]
        return {**spec, "error": (errors or lines or [f"exit {res.returncode}"])[-1]}
    return {**spec, **json.loads(res.stdout.strip().splitlines()[-1])}


def dispatch_worker(args: argparse.Namespace, worker: Callable[[dict], dict]) -> bool:
    """In a `run_worker` subprocess (`args.worker` set): print `worker(spec)` as the JSON line
    `run_worker` reads and return True; else False."""
    if not args.worker:
        return False
    print(json.dumps(worker(json.loads(args.worker))))
    return True


def compile_parser(doc: str, *, quick: str, batches: str, timeout: int) -> argparse.ArgumentParser:
    """The compile benchmarks' shared flags: --quick (help `quick`), --config, --batches
    (default `batches`), --set, --timeout (default `timeout` s per compile), hidden --worker."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help=quick)
    p.add_argument("--config", default="sd15", help="configs/<name> (default sd15)")
    p.add_argument("--batches", default=batches, help="per-device batch sizes, comma list")
    p.add_argument("--set", action="append", default=[], help="config override KEY=VALUE")
    p.add_argument("--timeout", type=int, default=timeout, help="seconds per compile")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    return p


def print_peaks(devices: Iterable[tuple[str, int, Any]]) -> None:
    """The roofline legend: per (name, memory bytes, o2a_jax.hardware.DevicePeak) one line of
    memory, dense bf16 peak and HBM bandwidth."""
    from o2a_jax.hardware import GIB

    print("roofline = max(FLOPs / dense bf16 peak, HBM bytes / HBM bandwidth), per device:")
    for name, memory_bytes, peak in devices:
        print(
            f"  {name}: {memory_bytes / GIB:.1f} GiB, {peak.bf16_flops / 1e12:g} TFLOP/s, "
            f"{peak.hbm_bytes_per_s / 1e9:g} GB/s"
        )


def experiment(name: str, overrides: Iterable[str] = ()):
    """The ExperimentConfig of configs/<name> with the KEY=VALUE `overrides` applied."""
    from o2a_jax.config import apply_overrides
    from o2a_jax.experiment import load_experiment

    return apply_overrides(load_experiment(name)[1], list(overrides))


def train_setup(cfg) -> tuple[Any, Any]:
    """(mesh over every device, TrainSetup) of `cfg`: what train.py builds (train.setup)."""
    import jax

    from o2a_jax.train import sharding
    from o2a_jax.train.setup import setup

    mesh = sharding.make_mesh(shape=cfg.parallel.resolve(jax.device_count()))
    cfg.train.check_devices(mesh.size)
    return mesh, setup(cfg, mesh)


def rng_struct(mesh):
    """The step's rng argument as a replicated ShapeDtypeStruct, to lower it on."""
    import jax

    from o2a_jax.train import sharding

    return jax.ShapeDtypeStruct((2,), "uint32", sharding=sharding.replicated(mesh))


@dataclasses.dataclass
class FirstStep:
    """A compiled train step after its first run: `state` is the state after that step (the
    step donates its input), `batch` the placed first batch, `loader` the loader past it."""

    mesh: Any
    loader: Any
    state: Any
    rng: Any
    batch: dict
    compiled: Any
    compile_s: float


def first_step(cfg, source) -> FirstStep:
    """`cfg`'s train step compiled on the first batch of `make_loader(cfg, source)` and run
    once on it from a fresh jitted init (rng 0), so later timings exclude compile and warm-up."""
    import jax

    from o2a_jax.train import sharding
    from o2a_jax.train.loop import make_loader
    from o2a_jax.train.step import compile_step

    mesh, built = train_setup(cfg)
    loader = make_loader(cfg, source)
    state = jax.jit(built.init_fn, out_shardings=built.shardings)(jax.random.PRNGKey(0))
    rng = jax.device_put(jax.random.PRNGKey(0), sharding.replicated(mesh))
    batch = sharding.host_to_global(next(loader), mesh)
    compiled, compile_s = compile_step(
        built.step,
        built.abstract,
        sharding.structs(batch, sharding.batch_sharding(mesh)),
        rng_struct(mesh),
    )
    state, metrics = compiled(state, batch, rng)
    jax.block_until_ready(metrics)
    return FirstStep(mesh, loader, state, rng, batch, compiled, compile_s)


def fixed_batch_seconds(run: FirstStep, repeats: int) -> float:
    """Seconds per step of `run.compiled` on its one placed batch over `repeats` steps, no host
    work; `run.state` becomes the state after them (the step donates its input)."""
    import jax

    start = time.perf_counter()
    for _ in range(repeats):
        run.state, metrics = run.compiled(run.state, run.batch, run.rng)
    jax.block_until_ready(metrics)
    return (time.perf_counter() - start) / repeats


def synthetic_records(data_cfg, n: int) -> list[dict]:
    """The first `n` pairs of the synthetic generator with `data_cfg`'s data settings."""
    from o2a_jax.data.source_factory import open_source

    source = open_source(dataclasses.replace(data_cfg, source="synthetic", sources=()))
    return [source[i] for i in range(n)]


def cycled(records: list[dict], count: int) -> list[dict]:
    """`count` records cycled from `records` (a pair source for `write_shards`)."""
    return [records[i % len(records)] for i in range(count)]
