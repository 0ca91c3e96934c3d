"""Pair-record shards: formats, and the project's loader over shard files against TPU demand.

Formats. Bytes per record, write and random-read (+ decode) time of the project's indexed
memory-mapped shard (o2a_jax.data.shards; PNG or JPEG RGB, masked float32 maps), of a per-record
`np.savez_compressed` payload in the same container and, when importable (e.g. `pip install
--target DIR array_record` + PYTHONPATH=DIR), of ArrayRecord holding the same encoded bytes.

Loader. `--loader-records` records are written (PNG RGB) into `--num-shards` shard files in a
temporary folder and read back the way training reads them: `open_source` (a
`ShardedPairSource`) and `loader_from_config` with the sd15 data settings (configs/sd15.py: crop
192, 64 symmetries, shuffled, prefetch 2, no augmentation), `--pairs-per-chip` pairs per batch.
Each loader is timed from its first batch (its prefetch thread starts there) over `--batches`
batches, for each of `--workers` decode threads and, as the control that separates the GIL from
a busy machine, `--processes` processes each running a one-worker loader on its slice of every
batch (the loader's process_index / process_count split). Rounds are interleaved; each row is
the median over `--rounds`. CPU time is the process's (all threads; the children's summed), the
figure to quote on a shared machine; the CPU seconds other processes used meanwhile (Linux
/proc/stat) say whether it was shared. A CPU profile of one synchronous worker (thread CPU
time) gives the share spent in calls that release the GIL (cv2.imdecode, zlib.decompress), hence
an Amdahl ceiling for decode threads that does not depend on the machine's load.

Demand. A TPU chip consumes `--pairs-per-chip` pairs per train step; at the compiler's roofline
step time (`--step-ms`, o2a_jax.tpu_compile / benchmarks/tpu_compile.py) that is
pairs / step time per chip, and `--roofline-fraction` of it at that fraction of roofline. The
defaults are the measured sd15 bf16+remat train step on v5e, ZeRO-2, 12 pairs per chip: 214 ms
per chip, memory-bound (FLOP time 34.6 ms), so 56 pairs/s per chip; a v5e-8 host has 8 chips
(`--chips-per-host`). Host cores = ceil(pairs/s per host x CPU s per pair of one worker)
(`tpu_demand`). Records come from the synthetic generator with the sd15 data settings and are
cycled to the record counts.

    python benchmarks/bench_data_shards.py
    python benchmarks/bench_data_shards.py --quick   # smoke run, a few seconds; not a measurement
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import io
import json
import math
import multiprocessing
import os
import pstats
import statistics
import tempfile
import time
from pathlib import Path

import common
import numpy as np

from o2a_jax.data import shards
from o2a_jax.data.config import DataConfig
from o2a_jax.data.loader import loader_from_config
from o2a_jax.data.record import PAIR_FIELDS
from o2a_jax.data.source_factory import open_source
from o2a_jax.experiment import load_experiment

GROUP_SIZE_NOTE = (
    "a random read of a 120 KB record takes 76 us with group_size:1 and 181 ms with "
    "group_size:65536"
)
GIL_FREE_CALLS = ("imdecode", "zlib.decompress")
"""C calls of the decode path that release the GIL (OpenCV's bindings; CPython's zlib)."""


# -- demand ----------------------------------------------------------------------------------
def tpu_demand(
    *, step_ms: float, pairs_per_chip: int, chips_per_host: int, roofline_fraction: float,
    cpu_s_per_pair: float,
) -> list[dict]:  # fmt: skip
    """Pairs/s TPU chips consume, and the host cores that takes at `cpu_s_per_pair`.

    Two rows, at the roofline step time `step_ms` (ms per step per chip) and at
    `roofline_fraction` of roofline throughput: pairs/s per chip = fraction x pairs_per_chip /
    (step_ms / 1000); per host = per chip x chips_per_host; host_cores = ceil(per host x
    cpu_s_per_pair), the product rounded to 1e-9 first so that an exact integer is not pushed up
    by float error. E.g. 12 pairs per 214 ms step: 56.07 pairs/s per chip, 448.6 per 8-chip host,
    23 cores at 0.05 CPU s per pair.
    """
    if step_ms <= 0 or pairs_per_chip < 1 or chips_per_host < 1 or cpu_s_per_pair < 0:
        raise ValueError(
            f"tpu_demand: expected step_ms > 0, pairs_per_chip >= 1, chips_per_host >= 1, "
            f"cpu_s_per_pair >= 0; got {step_ms}, {pairs_per_chip}, {chips_per_host}, "
            f"{cpu_s_per_pair}"
        )
    if not 0 < roofline_fraction <= 1:
        raise ValueError(f"tpu_demand: roofline_fraction {roofline_fraction}, expected (0, 1]")
    rows = []
    for label, fraction in (("roofline", 1.0), (f"{roofline_fraction:.0%} of roofline",
                                                roofline_fraction)):  # fmt: skip
        per_chip = fraction * pairs_per_chip / (step_ms / 1e3)
        per_host = per_chip * chips_per_host
        rows.append({
            "rate": label,
            "fraction": fraction,
            "pairs_per_s_per_chip": per_chip,
            "pairs_per_s_per_host": per_host,
            "host_cores": math.ceil(round(per_host * cpu_s_per_pair, 9)),
        })  # fmt: skip
    return rows


# -- records and formats ---------------------------------------------------------------------
def _records(data_cfg: DataConfig, n_unique: int) -> list[dict]:
    source = open_source(dataclasses.replace(data_cfg, source="synthetic"))
    return [source[i] for i in range(n_unique)]


class _Cycle:
    """`count` records cycled from a list (a PairSource for `shards.write_shards`)."""

    def __init__(self, records: list[dict], count: int) -> None:
        self.records, self.count = records, count

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, index: int) -> dict:
        return self.records[index % len(self.records)]


def _npz_bytes(record: dict) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **record)
    return buf.getvalue()


def _npz_decode(data) -> dict:
    with np.load(io.BytesIO(bytes(data))) as z:
        return {k: z[k] for k in PAIR_FIELDS}


def _time_reads(fetch, decode, n: int, reads: int, seed: int = 0) -> tuple[float, float]:
    order = np.random.default_rng(seed).integers(0, n, reads)
    t0 = time.perf_counter()
    blobs = [fetch(int(i)) for i in order]
    t1 = time.perf_counter()
    for b in blobs:
        decode(b)
    t2 = time.perf_counter()
    return (t1 - t0) / reads * 1e6, (t2 - t1) / reads * 1e3


def bench_formats(unique: list[dict], n_records: int, reads: int, tmp: Path) -> tuple[list, str]:
    """Rows (name, bytes/record, write ms, fetch us, decode ms) and the ArrayRecord status."""
    records = [unique[i % len(unique)] for i in range(n_records)]
    rows = []
    crop, nsym = records[0]["ref_rgb"].shape[0], unique[0]["sym_transforms"].shape[0]

    for codec in ("png", "jpeg"):
        path = tmp / f"{codec}.o2ashard"
        t0 = time.perf_counter()
        with shards.ShardWriter(path, crop_size=crop, max_symmetries=nsym, rgb_codec=codec) as w:
            for r in records:
                w.add(r)
        write_ms = (time.perf_counter() - t0) / len(records) * 1e3
        reader = shards.ShardReader(path)
        offs, mm, codecs = reader._offsets, reader._mm, reader.header["codecs"]

        def fetch(i, offs=offs, mm=mm):
            return memoryview(mm)[int(offs[i]) : int(offs[i + 1])]

        def decode(b, codecs=codecs):
            return shards.decode_record(b, codecs, crop, nsym)

        fetch_us, dec_ms = _time_reads(fetch, decode, len(records), reads)
        rows.append((f"o2a shard, {codec} rgb", path.stat().st_size / len(records), write_ms,
                     fetch_us, dec_ms))  # fmt: skip

    # npz payloads in the same container layout (bytes + offsets), memory-mapped.
    blobs = [_npz_bytes(r) for r in unique]
    n_write = min(64, n_records)
    t0 = time.perf_counter()
    for r in records[:n_write]:
        _npz_bytes(r)
    npz_write_ms = (time.perf_counter() - t0) / n_write * 1e3
    sizes = [len(blobs[i % len(blobs)]) for i in range(n_records)]
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    npz_path = tmp / "npz.bin"
    with open(npz_path, "wb") as f:
        for i in range(n_records):
            f.write(blobs[i % len(blobs)])
    npz_mm = np.memmap(npz_path, np.uint8, "r")
    fetch_us, dec_ms = _time_reads(
        lambda i: npz_mm[offsets[i] : offsets[i + 1]], _npz_decode, n_records, reads
    )
    rows.append(("npz_compressed float32", float(np.mean(sizes)), npz_write_ms, fetch_us, dec_ms))

    try:
        from array_record.python.array_record_module import ArrayRecordReader, ArrayRecordWriter
    except ImportError:
        return rows, "not installed"
    codecs = shards.field_codecs("png")
    encoded = [shards.encode_record(r, codecs) for r in unique]
    ar_path = tmp / "pairs.array_record"
    t0 = time.perf_counter()
    writer = ArrayRecordWriter(str(ar_path), "group_size:1")
    for i in range(n_records):
        writer.write(encoded[i % len(encoded)])
    writer.close()
    ar_write_ms = (time.perf_counter() - t0) / n_records * 1e3
    ar_reader = ArrayRecordReader(str(ar_path))
    fetch_us, dec_ms = _time_reads(
        lambda i: ar_reader.read([i])[0],
        lambda b: shards.decode_record(b, codecs, crop, nsym),
        n_records,
        reads,
    )
    rows.append(("ArrayRecord, same bytes", ar_path.stat().st_size / n_records, ar_write_ms,
                 fetch_us, dec_ms))  # fmt: skip
    return rows, "measured"


# -- loader ----------------------------------------------------------------------------------
def _cpu_s() -> float:
    """CPU seconds of this process and its waited-for children."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _machine_busy_s() -> float | None:
    """CPU seconds all processes have used since boot (Linux /proc/stat), else None."""
    try:
        return common.machine_busy_s()
    except OSError:
        return None


def _time_loader(data_cfg: DataConfig, batch: int, workers: int, batches: int) -> dict:
    """Wall and CPU seconds of a loader's first `batches` batches (prefetch starts at the first)."""
    source = open_source(data_cfg)
    loader = loader_from_config(data_cfg, source, global_batch_size=batch, workers=workers)
    w0, c0 = time.perf_counter(), time.process_time()
    for _ in range(batches):
        next(loader)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    loader.close()
    return {"wall_s": wall, "cpu_s": cpu, "pairs": batches * batch}


def _process_child(data_cfg, batch, index, count, batches, barrier, results) -> None:
    """One of `count` processes: a one-worker loader on slice `index` of every global batch."""
    _time_loader(data_cfg, batch, 1, 1)  # imports, codecs and page cache warm, untimed
    source = open_source(data_cfg)
    loader = loader_from_config(
        data_cfg, source, global_batch_size=batch, process_index=index, process_count=count
    )
    barrier.wait()
    w0, c0 = time.monotonic(), time.process_time()
    for _ in range(batches):
        next(loader)
    results.put((w0, time.monotonic(), time.process_time() - c0))
    loader.close()


def _time_processes(data_cfg: DataConfig, batch: int, count: int, batches: int) -> dict:
    ctx = multiprocessing.get_context("spawn")
    barrier, results = ctx.Barrier(count), ctx.Queue()
    procs = [
        ctx.Process(target=_process_child,
                    args=(data_cfg, batch, i, count, batches, barrier, results))
        for i in range(count)
    ]  # fmt: skip
    for p in procs:
        p.start()
    out = [results.get() for _ in procs]
    for p in procs:
        p.join()
        if p.exitcode:
            raise RuntimeError(f"loader process exited with code {p.exitcode}")
    wall = max(r[1] for r in out) - min(r[0] for r in out)
    return {"wall_s": wall, "cpu_s": sum(r[2] for r in out), "pairs": batches * batch}


def gil_profile(data_cfg: DataConfig, batch: int, batches: int) -> dict:
    """Share of one synchronous worker's thread CPU time in GIL-releasing and in all C calls."""
    cfg = dataclasses.replace(data_cfg, prefetch=0)
    loader = loader_from_config(cfg, open_source(cfg), global_batch_size=batch)
    next(loader)
    prof = cProfile.Profile(time.thread_time)
    prof.enable()
    for _ in range(batches):
        next(loader)
    prof.disable()
    loader.close()
    stats = pstats.Stats(prof).stats  # (file, line, name) -> (cc, nc, tottime, cumtime, callers)
    total = sum(v[2] for v in stats.values())
    free = sum(v[2] for k, v in stats.items() if any(c in k[2] for c in GIL_FREE_CALLS))
    c_calls = sum(v[2] for k, v in stats.items() if k[0] == "~")
    return {"gil_free_share": free / total, "c_call_share": c_calls / total}


def bench_loader(data_cfg: DataConfig, batch: int, workers: list[int], processes: int,
                 batches: int, rounds: int) -> tuple[list[dict], float | None]:  # fmt: skip
    """Median rows per loader setting, and the CPUs other processes kept busy meanwhile."""
    _time_loader(data_cfg, batch, max(workers), 2)  # warm-up: codecs, page cache
    settings = [(f"PairLoader, {w} worker{'s' if w > 1 else ''}", w, 1) for w in workers]
    if processes > 1:
        settings.append((f"{processes} processes x 1 worker", 1, processes))
    runs: dict[str, list[dict]] = {name: [] for name, _, _ in settings}
    busy0, ours0, wall0 = _machine_busy_s(), _cpu_s(), time.perf_counter()
    for _ in range(rounds):
        for name, w, procs in settings:
            if procs == 1:
                runs[name].append(_time_loader(data_cfg, batch, w, batches))
            else:
                runs[name].append(_time_processes(data_cfg, batch, procs, batches))
    busy1, ours1, wall1 = _machine_busy_s(), _cpu_s(), time.perf_counter()
    others = None
    if busy0 is not None and busy1 is not None:
        others = max(0.0, (busy1 - busy0) - (ours1 - ours0)) / (wall1 - wall0)
    rows = []
    for name, w, procs in settings:
        rs = runs[name]
        rows.append({
            "loader": name,
            "workers": w,
            "processes": procs,
            "pairs_per_s": statistics.median(r["pairs"] / r["wall_s"] for r in rs),
            "cpu_s_per_pair": statistics.median(r["cpu_s"] / r["pairs"] for r in rs),
            "cores_busy": statistics.median(r["cpu_s"] / r["wall_s"] for r in rs),
        })  # fmt: skip
    for r in rows:
        r["speedup"] = r["pairs_per_s"] / rows[0]["pairs_per_s"]
    return rows, others


def conclusion(
    rows: list[dict], demand: list[dict], gil: dict, loaded: bool
) -> tuple[list[str], dict]:
    """Sentences on whether the thread loader feeds the demand, and {rate: delivered enough}."""
    threads = [r for r in rows if r["processes"] == 1]
    procs = [r for r in rows if r["processes"] > 1]
    best = max(threads, key=lambda r: r["pairs_per_s"])
    max_workers = max(r["workers"] for r in threads)
    lines = []
    if len(threads) > 1:
        t = threads[-1]
        line = f"{t['workers']} thread workers: {t['speedup']:.2f}x one worker"
        if procs:
            p = procs[0]
            line += f"; {p['processes']} processes: {p['speedup']:.2f}x"
            if p["cores_busy"] < 0.75 * p["processes"]:
                line += (f". The machine gave the benchmark only {p['cores_busy']:.1f} cores "
                         "(other processes used the rest), so neither scaled: this run cannot "
                         "show thread scaling")  # fmt: skip
            elif t["speedup"] < 0.85 * p["speedup"]:
                line += (f". Threads reach only {t['speedup'] / p['speedup']:.0%} of processes "
                         "on the same machine: GIL-bound")  # fmt: skip
            else:
                share = t["speedup"] / p["speedup"]
                line += (f". Threads reach {share:.0%} of processes on the same machine: the GIL "
                         f"costs little at {t['workers']} workers")  # fmt: skip
        lines.append(line + ".")
    lo = 1 / max(1e-9, 1 - gil["gil_free_share"])
    lines.append(
        f"At least {gil['gil_free_share']:.0%} of one worker's CPU time is in cv2.imdecode + "
        f"zlib.decompress, which release the GIL: decode threads can reach >= {lo:.1f}x one "
        "worker (Amdahl; numpy's casts and copies also release it but are not counted)."
    )
    enough = {}
    for d in demand:
        need, cores = d["pairs_per_s_per_host"], d["host_cores"]
        enough[d["rate"]] = best["pairs_per_s"] >= need
        line = (f"At {d['rate']} a v5e-8 host needs {need:.0f} pairs/s = {cores} cores at "
                f"{rows[0]['cpu_s_per_pair'] * 1e3:.1f} CPU ms per pair; "
                f"{best['loader']} delivered {best['pairs_per_s']:.0f} here")  # fmt: skip
        if enough[d["rate"]]:
            line += ": the thread loader feeds it (if the host's cores decode as fast as these)."
        elif cores <= max_workers:
            line += (f": short of it with {max_workers} workers"
                     f"{' on this shared machine' if loaded else ''}.")  # fmt: skip
        else:
            line += (
                f": it would need ~{cores} thread workers scaling ~{cores}x, which this "
                f"machine cannot show and the GIL bound (>= {lo:.1f}x) does not assure."
            )
        lines.append(line)
    if not all(enough.values()):
        lines.append(
            "What scales past that: worker processes, each with its own GIL, e.g. grain's worker "
            f"processes over ArrayRecord with group_size:1 ({GROUP_SIZE_NOTE})."
        )
    return lines, enough


# -- main ------------------------------------------------------------------------------------
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="smoke run, a few seconds")
    parser.add_argument("--config", default="sd15", help="experiment config of the data settings")
    parser.add_argument("--records", type=int, default=512, help="format section records")
    parser.add_argument("--unique", type=int, default=16, help="distinct records, cycled")
    parser.add_argument("--reads", type=int, default=400)
    parser.add_argument("--loader-records", type=int, default=240)
    parser.add_argument("--num-shards", type=int, default=4)
    parser.add_argument("--batches", type=int, default=30, help="timed batches per loader")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--processes", type=int, default=2, help="control; 0 = skip")
    parser.add_argument("--step-ms", type=float, default=214.0,
                        help="roofline train-step time per chip (ms)")  # fmt: skip
    parser.add_argument("--pairs-per-chip", type=int, default=12)
    parser.add_argument("--chips-per-host", type=int, default=8)
    parser.add_argument("--roofline-fraction", type=float, default=0.4)
    args = parser.parse_args()
    if args.quick:
        args.records, args.unique, args.reads = 24, 4, 24
        args.loader_records, args.batches, args.rounds = 24, 2, 1
    if args.workers[0] != 1:
        parser.error("--workers: the first entry must be 1 (the one-worker reference)")

    load0 = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    _, exp = load_experiment(args.config)
    data_cfg = exp.data
    t0 = time.perf_counter()
    unique = _records(data_cfg, args.unique)
    gen_ms = (time.perf_counter() - t0) / args.unique * 1e3
    raw_bytes = sum(np.asarray(v).nbytes for v in unique[0].values())

    with tempfile.TemporaryDirectory(prefix="bench_data_shards_") as tmp_name:
        tmp = Path(tmp_name)
        rows, array_record = bench_formats(unique, args.records, args.reads, tmp)
        root = tmp / "shards"
        shards.write_shards(
            _Cycle(unique, args.loader_records), root, args.num_shards,
            crop_size=data_cfg.crop_size, max_symmetries=data_cfg.max_symmetries,
        )  # fmt: skip
        shard_cfg = dataclasses.replace(data_cfg, source="shards", root=str(root))
        loader_rows, others = bench_loader(shard_cfg, args.pairs_per_chip, args.workers,
                                           args.processes, args.batches, args.rounds)  # fmt: skip
        gil = gil_profile(shard_cfg, args.pairs_per_chip, max(2, args.batches // 3))

    demand = tpu_demand(
        step_ms=args.step_ms, pairs_per_chip=args.pairs_per_chip,
        chips_per_host=args.chips_per_host, roofline_fraction=args.roofline_fraction,
        cpu_s_per_pair=loader_rows[0]["cpu_s_per_pair"],
    )  # fmt: skip
    loaded = others is not None and others > 0.25
    lines, enough = conclusion(loader_rows, demand, gil, loaded)
    machine = common.machine(
        with_jax=False,
        load_average_1min_at_start=load0,
        other_processes_cpus_busy=others,
        loaded=loaded,
    )

    print(f"{'format':<28}{'KiB/rec':>10}{'write ms':>10}{'fetch us':>10}{'decode ms':>11}")
    for name, size, write_ms, fetch_us, dec_ms in rows:
        print(f"{name:<28}{size / 1024:>10.1f}{write_ms:>10.2f}{fetch_us:>10.1f}{dec_ms:>11.2f}")
    print(f"raw record (uncompressed): {raw_bytes / 1024:.1f} KiB; synthetic generation "
          f"{gen_ms:.0f} ms / pair (image {data_cfg.synthetic.image_size})")  # fmt: skip
    print()
    print(
        f"Loader over {args.num_shards} shard files ({args.config} data settings: crop "
        f"{data_cfg.crop_size}, png rgb, {args.loader_records} records), batch "
        f"{args.pairs_per_chip}, {args.batches} batches, median of {args.rounds} rounds"
    )
    print(f"{'loader':<28}{'pairs/s':>9}{'CPU ms/pair':>13}{'cores busy':>12}{'x 1 worker':>12}")
    for r in loader_rows:
        print(f"{r['loader']:<28}{r['pairs_per_s']:>9.1f}{r['cpu_s_per_pair'] * 1e3:>13.2f}"
              f"{r['cores_busy']:>12.2f}{r['speedup']:>12.2f}")  # fmt: skip
    print()
    print(
        f"TPU demand: {args.pairs_per_chip} pairs per chip per step, roofline step "
        f"{args.step_ms:g} ms per chip (default: sd15 bf16+remat train step, v5e, ZeRO-2, "
        f"memory-bound), {args.chips_per_host} chips per host"
    )
    print(f"{'rate':<22}{'pairs/s/chip':>13}{'pairs/s/host':>14}{'host cores':>12}")
    for d in demand:
        print(f"{d['rate']:<22}{d['pairs_per_s_per_chip']:>13.1f}"
              f"{d['pairs_per_s_per_host']:>14.1f}{d['host_cores']:>12d}")  # fmt: skip
    print()
    for line in lines:
        print(line)
    busy = "unknown" if others is None else f"{others:.2f}"
    state = "LOADED: a shared machine" if loaded else "otherwise idle"
    print(f"machine: {machine['cpu_model']} ({machine['cpu_count']} CPUs), "
          f"{machine['platform']}, python {machine['python']}, numpy {machine['numpy']}; other "
          f"processes kept {busy} CPUs busy during the loader runs ({state}); 1-min load "
          f"average at start {load0}")  # fmt: skip
    result = {
        "benchmark": "bench_data_shards",
        "machine": machine,
        "records": args.records,
        "raw_kib": raw_bytes / 1024,
        "synthetic_ms_per_pair": gen_ms,
        "array_record": array_record,
        "formats": {
            name: {"kib": s / 1024, "write_ms": w, "fetch_us": f, "decode_ms": d}
            for name, s, w, f, d in rows
        },
        "loader": loader_rows,
        "gil_profile": gil,
        "demand": demand,
        "thread_loader_delivers": enough,
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
