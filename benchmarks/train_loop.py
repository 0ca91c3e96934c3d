"""Training-loop benchmark: a loop that syncs with the device every step vs `train()`.

Both run the `tiny` config's compiled train step (without UNet attention, for a shorter
compile) on the same pairs (rendered once, then
served from memory) through a source that sleeps `--host-ms` per pair, a stand-in for a host
that reads and decodes its data (the loader's thread prefetch is off, `data.prefetch=0`, so
that host work happens in the loop's thread):

  sync   the pattern `train()` had before: take the batch, place it, dispatch the step, then
         `jax.device_get` its metrics, every step (host work and device work in series);
  loop   `o2a_jax.train.loop.train` (device prefetch, metrics read at log steps only).

Reported: the device-only step time (fixed batch), the host's time to take and place one
batch, then per loop the step time, steps/s, the share of wall time the host spent taking and
placing batches (data share) and, for sync, the share it spent blocked in device_get. With
overlap the loop's step time approaches max(host, device) instead of their sum.

usage: python benchmarks/train_loop.py [--steps N] [--host-ms MS] [--quick]
Prints a table, the machine, then one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import common

from o2a_jax import host_memory


class SleepySource:
    """`records` served from memory after sleeping `seconds` per pair (a slow host)."""

    def __init__(self, records: list[dict], seconds: float):
        self.records, self.seconds = records, seconds

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> dict:
        time.sleep(self.seconds)
        return self.records[index]


def _config(steps: int):
    return common.experiment(
        "tiny",
        [
            f"train.steps={steps}",
            f"train.log_every={max(steps // 4, 1)}",
            f"train.checkpoint_every={steps}",
            "train.warmup_steps=0",
            "data.prefetch=0",
            "model.unet_attention_resolutions=[]",  # halves the compile, as the resume test
        ],
    )


def sync_loop(cfg, source, steps: int) -> dict:
    """The per-step-sync pattern on `train()`'s own setup; step time and the device wait."""
    import jax

    from o2a_jax.train import sharding

    run = common.first_step(cfg, source)
    device_s = common.fixed_batch_seconds(run, steps)
    host_s, wait, start = 0.0, 0.0, time.perf_counter()
    for _ in range(steps):
        t = time.perf_counter()
        batch = sharding.host_to_global(next(run.loader), run.mesh)
        host_s += time.perf_counter() - t
        run.state, metrics = run.compiled(run.state, batch, run.rng)
        t = time.perf_counter()
        jax.device_get(metrics)
        wait += time.perf_counter() - t
    total = time.perf_counter() - start
    return {
        "device_step_s": device_s,
        "host_batch_s": host_s / steps,
        "step_s": total / steps,
        "data_share": host_s / total,
        "device_wait_share": wait / total,
    }


def new_loop(cfg, source) -> dict:
    """`train()` on `source`; step time and data share from its log windows after the first."""
    from o2a_jax.train.loop import train

    with tempfile.TemporaryDirectory(prefix="o2a_bench_loop_") as workdir:
        train(cfg, workdir, source=source)
        rows = [json.loads(x) for x in (Path(workdir) / "metrics.jsonl").read_text().splitlines()]
    steady = rows[1:] or rows
    step_s = statistics.median(r["step_seconds"] for r in steady)
    data = statistics.median(r["data_wait_frac"] for r in steady)
    return {"step_s": step_s, "data_share": data, "device_wait_share": None}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=16)
    p.add_argument("--host-ms", type=float, default=30.0, help="host sleep per pair (ms)")
    p.add_argument("--quick", action="store_true", help="8 steps")
    args = p.parse_args()
    host_memory.reexec_with_huge_pages()
    steps = 8 if args.quick else args.steps
    cfg = _config(steps)

    from o2a_jax.data.source_factory import open_source

    pairs = open_source(cfg.data)
    records = [pairs[i] for i in range(2 * cfg.train.global_batch_size)]
    source = SleepySource(records, args.host_ms / 1000)
    sync = sync_loop(cfg, source, steps)
    loop = new_loop(cfg, source)
    print(f"tiny, batch {cfg.train.global_batch_size}, host sleep {args.host_ms:g} ms per pair")
    print(f"device-only step {1e3 * sync['device_step_s']:.1f} ms, host batch (take + place) "
          f"{1e3 * sync['host_batch_s']:.1f} ms")  # fmt: skip
    print(f"{'loop':<6} {'step ms':>8} {'steps/s':>8} {'data share':>11} {'device-wait':>12}")
    for name, row in (("sync", sync), ("loop", loop)):
        wait = row["device_wait_share"]
        print(
            f"{name:<6} {1e3 * row['step_s']:>8.1f} {1 / row['step_s']:>8.2f} "
            f"{row['data_share']:>11.2f} {'-' if wait is None else f'{wait:.2f}':>12}"
        )
    machine = common.machine()
    print(f"machine: {machine}")
    print(json.dumps({"benchmark": "train_loop", "steps": steps, "host_ms_per_pair":
                      args.host_ms, "sync": sync, "loop": loop, "machine": machine}))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
