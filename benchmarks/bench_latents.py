"""The input side of `data.query_input`: CPU ms per pair to read a shard record, RGB vs latents.

Synthetic pairs with the data settings of `--config` (sd15: 192 x 192 crops, PNG RGB) are
cycled into `--records` records in `--num-shards` shard files in a temporary folder; each
shard gets a query-latent sidecar of the latent shape of that config's model (the values are
an 8 x 8 pooling of the crop, written by `write_query_latents`: the read cost does not depend
on them, and no VAE is run here). Every record is then read in a random order the way training
reads it (`ShardedPairSource[i]`, query_input "rgb": every field decoded, the query PNG
included; "latents": the query PNG skipped, the float32 latent copied from the memory-mapped
sidecar). Rounds alternate the two; each row is the median over `--rounds` of process CPU ms
and wall ms per pair, one thread.

    python benchmarks/bench_latents.py
    python benchmarks/bench_latents.py --quick    # smoke run, seconds; not a measurement
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import tempfile
import time
from pathlib import Path

import common
import numpy as np

from o2a_jax.data.shards import ShardedPairSource, write_shards
from o2a_jax.data.shards.latents import EncoderInfo, write_query_latents
from o2a_jax.experiment import load_experiment
from o2a_jax.models.one2any import query_latent_shape


def _pooled(shape):
    h, w, c = shape

    def encode(crops: np.ndarray) -> np.ndarray:
        k, size = len(crops), crops.shape[1]
        pooled = crops.reshape(k, h, size // h, w, size // w, 3).mean(axis=(2, 4))
        return np.repeat(pooled[..., :1], c, axis=-1).astype(np.float32)

    return encode


def _time_reads(source, order: np.ndarray) -> tuple[float, float]:
    """(CPU ms, wall ms) per record over `order`."""
    cpu, wall = time.process_time(), time.perf_counter()
    for i in order:
        source[int(i)]
    n = len(order)
    return 1e3 * (time.process_time() - cpu) / n, 1e3 * (time.perf_counter() - wall) / n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="smoke run, seconds")
    parser.add_argument("--config", default="sd15", help="experiment config (data + model)")
    parser.add_argument("--records", type=int, default=256)
    parser.add_argument("--unique", type=int, default=16, help="distinct records, cycled")
    parser.add_argument("--num-shards", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    if args.quick:
        args.config, args.records, args.unique, args.rounds = "tiny", 16, 4, 1
    _, exp = load_experiment(args.config)
    data = dataclasses.replace(exp.data, query_input="rgb")
    records = common.synthetic_records(data, args.unique)
    shape = query_latent_shape(exp.model, data.crop_size)
    rows = {"rgb": ([], []), "latents": ([], [])}
    with tempfile.TemporaryDirectory() as tmp:
        write_shards(
            common.cycled(records, args.records), tmp, args.num_shards, crop_size=data.crop_size,
            max_symmetries=data.max_symmetries,
        )  # fmt: skip
        info = EncoderInfo("sha256:benchmark", {}, lambda crop: shape, batch_size=16)
        write_query_latents(ShardedPairSource(tmp).shards, _pooled(shape), info)
        sources = {kind: ShardedPairSource(Path(tmp), kind) for kind in rows}
        order = np.random.default_rng(0).permutation(args.records)
        for _ in range(args.rounds):
            for kind, source in sources.items():
                cpu, wall = _time_reads(source, order)
                rows[kind][0].append(cpu)
                rows[kind][1].append(wall)
    result = {
        kind: {"cpu_ms_per_pair": statistics.median(c), "wall_ms_per_pair": statistics.median(w)}
        for kind, (c, w) in rows.items()
    }
    print(f"{args.config}: {data.crop_size} px crops, latent {shape}, {args.records} records, "
          f"median of {args.rounds} rounds, one thread")  # fmt: skip
    print(f"{'query_input':<14}{'CPU ms/pair':>14}{'wall ms/pair':>14}")
    for kind, row in result.items():
        print(f"{kind:<14}{row['cpu_ms_per_pair']:>14.3f}{row['wall_ms_per_pair']:>14.3f}")
    saved = 1 - result["latents"]["cpu_ms_per_pair"] / result["rgb"]["cpu_ms_per_pair"]
    print(f"latents save {100 * saved:.1f} % of the CPU per pair")
    machine = common.machine()
    print("machine:", machine)
    print(json.dumps({"benchmark": "bench_latents", "config": args.config, "quick": args.quick,
                      "records": args.records, "latent_shape": shape, "results": result,
                      "cpu_saved_fraction": saved, "machine": machine}))  # fmt: skip


if __name__ == "__main__":
    main()
