"""Pair-record shards: formats, and the project's loader over shard files against TPU demand.

Formats. Bytes per record, write and random-read (+ decode) time of the project's indexed
memory-mapped shard (o2a_jax.data.shards; PNG or JPEG RGB, masked float32 maps), of a per-record
`np.savez_compressed` payload in the same container and, when importable (e.g. `pip install
--target DIR array_record` + PYTHONPATH=DIR), of ArrayRecord holding the same encoded bytes.

Decode. A CPU profile of `--reads` shard-record decodes names the five largest costs (own CPU
time per call site), and the masked float32 maps' stored and raw bytes say what dropping their
zlib would cost on disk.

Loader. `--loader-records` records are written (PNG RGB) into `--num-shards` shard files in a
temporary folder and read back the way training reads them: `open_source` (a
`ShardedPairSource`) and `loader_from_config` with the sd15 data settings (configs/sd15.py: crop
192, 64 symmetries, shuffled, prefetch 2, no augmentation), `--batch` pairs per batch. Rows: the
thread loader (`PairLoader`) with each of `--workers` decode threads, the worker-process loader
(`ProcessPairLoader`, o2a_jax.data.worker_loader) with each of `--worker-processes` processes,
and as a control `--processes` independent processes each running a one-thread loader on its
slice of every batch. Each loader is timed over `--batches` batches after `--warm-batches`
untimed ones (thread start, worker spawn and imports); rounds are interleaved and each row is
the median over `--rounds`. CPU time is this process's (all threads) plus its worker
processes' (Linux /proc), the children's summed for the control: the figure to quote on a
shared machine; the CPU seconds other processes used meanwhile (Linux /proc/stat) say whether
it was shared. A CPU profile of one synchronous thread worker gives the share spent in calls
that release the GIL (cv2.imdecode, zlib.decompress), hence an Amdahl ceiling for threads.

Demand. A TPU chip consumes P pairs per train step; at the compiler's roofline step time
(o2a_jax.tpu_compile / benchmarks/tpu_compile.py) that is P / step time per chip, and
`--roofline-fraction` of it at that fraction of roofline. `--demand` lists (P, step ms)
points; the defaults are the sd15 bf16-activation train step on v5e (remat, ZeRO-2): 12 pairs
per 177.6 ms (67.6 pairs/s per chip, 541 per v5e-8 host) and 32 pairs per 275.7 ms (116.1 per
chip, 929 per host); `--chips-per-host` 8. Host cores = ceil(pairs/s per host x CPU s per pair)
(`tpu_demand`), for the one-thread loader and for the loader with the most worker processes.
Records come from the synthetic generator with the sd15 data settings and are cycled to the
record counts.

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
import resource
import statistics
import struct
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
    records = common.cycled(unique, n_records)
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


def _worker_cpu_s() -> float:
    """CPU seconds so far of this process's live grain worker processes (Linux /proc)."""
    total = 0.0
    for child in multiprocessing.active_children():
        if not child.name.startswith("grain-"):
            continue
        with open(f"/proc/{child.pid}/stat") as f:
            rest = f.read().rsplit(") ", 1)[1].split()
        total += (int(rest[11]) + int(rest[12])) / os.sysconf("SC_CLK_TCK")
    return total


def _time_loader(data_cfg: DataConfig, batch: int, batches: int, warm: int, *, workers: int = 1,
                 worker_processes: int = 0) -> dict:  # fmt: skip
    """Wall and CPU seconds (this process's threads + its worker processes) of `batches`
    batches after the first `warm` (thread / process start-up, imports)."""
    loader = loader_from_config(data_cfg, open_source(data_cfg), global_batch_size=batch,
                                workers=workers, worker_processes=worker_processes)  # fmt: skip
    for _ in range(warm):
        next(loader)
    w0, c0, k0 = time.perf_counter(), time.process_time(), _worker_cpu_s()
    for _ in range(batches):
        next(loader)
    wall = time.perf_counter() - w0
    cpu = time.process_time() - c0 + _worker_cpu_s() - k0
    loader.close()
    return {"wall_s": wall, "cpu_s": cpu, "pairs": batches * batch}


def _process_child(data_cfg, batch, index, count, batches, warm, barrier, results) -> None:
    """One of `count` processes: a one-worker loader on slice `index` of every global batch."""
    loader = loader_from_config(
        data_cfg, open_source(data_cfg), global_batch_size=batch, process_index=index,
        process_count=count,
    )  # fmt: skip
    for _ in range(warm):
        next(loader)
    barrier.wait()
    w0, c0 = time.monotonic(), time.process_time()
    for _ in range(batches):
        next(loader)
    results.put((w0, time.monotonic(), time.process_time() - c0))
    loader.close()


def _time_processes(data_cfg: DataConfig, batch: int, count: int, batches: int, warm: int) -> dict:
    ctx = multiprocessing.get_context("spawn")
    barrier, results = ctx.Barrier(count), ctx.Queue()
    procs = [
        ctx.Process(target=_process_child,
                    args=(data_cfg, batch, i, count, batches, warm, barrier, results))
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


def decode_profile(source: shards.ShardedPairSource, reads: int) -> tuple[list[dict], float]:
    """The five largest costs (own CPU time) of `reads` record decodes in this process (name,
    share, ms/record), and the minor page faults per record (fresh pages the decode touched)."""
    source[0]
    faults0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    prof = cProfile.Profile(time.process_time)
    prof.enable()
    for i in range(reads):
        source[i % len(source)]
    prof.disable()
    faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults0) / reads
    stats = pstats.Stats(prof).stats
    total = sum(v[2] for v in stats.values())
    top = sorted(stats.items(), key=lambda kv: -kv[1][2])[:5]
    return [{"call": k[2] if k[0] == "~" else f"{Path(k[0]).name}:{k[2]}", "share": v[2] / total,
             "ms_per_record": v[2] / reads * 1e3} for k, v in top], faults  # fmt: skip


def map_bytes(records: list[dict]) -> tuple[float, float]:
    """Mean bytes per record of the four masked float32 maps: stored (masked_f32z) and raw."""
    codecs = shards.field_codecs("png")
    stored = raw = 0
    for record in records:
        data, pos = shards.encode_record(record, codecs), 0
        for name in PAIR_FIELDS:  # the record layout: uint32 length | payload, per field
            (length,) = struct.unpack_from("<I", data, pos)
            if codecs[name] == "masked_f32z":
                stored += length
                raw += 12 * int(record[name.split("_")[0] + "_mask"].sum())
            pos += 4 + length
    return stored / len(records), raw / len(records)


def bench_loader(data_cfg: DataConfig, batch: int, workers: list[int], worker_processes: list[int],
                 processes: int, batches: int, warm: int,
                 rounds: int) -> tuple[list[dict], float | None]:  # fmt: skip
    """Median rows per loader setting, and the CPUs other processes kept busy meanwhile."""
    settings = [(f"PairLoader, {w} thread{'s' if w > 1 else ''}", "threads", w) for w in workers]
    settings += [(f"ProcessPairLoader, {n} process{'es' if n > 1 else ''}", "worker_processes", n)
                 for n in worker_processes]  # fmt: skip
    if processes > 1:
        settings.append((f"{processes} independent loaders", "control", processes))
    _time_loader(data_cfg, batch, 2, 0, workers=max(workers))  # warm-up: codecs, page cache
    runs: dict[str, list[dict]] = {name: [] for name, _, _ in settings}
    busy0, ours0, wall0 = _machine_busy_s(), _cpu_s(), time.perf_counter()
    for _ in range(rounds):
        for name, kind, n in settings:
            if kind == "threads":
                runs[name].append(_time_loader(data_cfg, batch, batches, warm, workers=n))
            elif kind == "worker_processes":
                runs[name].append(_time_loader(data_cfg, batch, batches, warm,
                                               worker_processes=n))  # fmt: skip
            else:
                runs[name].append(_time_processes(data_cfg, batch, n, batches, warm))
    busy1, ours1, wall1 = _machine_busy_s(), _cpu_s(), time.perf_counter()
    others = None
    if busy0 is not None and busy1 is not None:
        # worker processes are waited for at close, so their CPU is in ours (children)
        others = max(0.0, (busy1 - busy0) - (ours1 - ours0)) / (wall1 - wall0)
    rows = []
    for name, kind, n in settings:
        rs = runs[name]
        rows.append({
            "loader": name,
            "kind": kind,
            "count": n,
            "pairs_per_s": statistics.median(r["pairs"] / r["wall_s"] for r in rs),
            "cpu_s_per_pair": statistics.median(r["cpu_s"] / r["pairs"] for r in rs),
            "cores_busy": statistics.median(r["cpu_s"] / r["wall_s"] for r in rs),
        })  # fmt: skip
    for r in rows:
        same_one = [o for o in rows if o["kind"] == r["kind"] and o["count"] == 1]
        r["speedup"] = r["pairs_per_s"] / (same_one or rows)[0]["pairs_per_s"]
    return rows, others


def _scaling_line(rows: list[dict]) -> str:
    parts = []
    for kind, unit in (("threads", "thread"), ("worker_processes", "process")):
        many = [r for r in rows if r["kind"] == kind and r["count"] > 1]
        if many:
            r = many[-1]
            parts.append(f"{r['loader']}: {r['speedup']:.2f}x one {unit}")
    control = [r for r in rows if r["kind"] == "control"]
    if control:
        parts.append(f"{control[0]['loader']} (control, no shared parent): "
                     f"{control[0]['speedup']:.2f}x one thread")  # fmt: skip
    line = "; ".join(parts)
    procs = [r for r in rows if r["kind"] == "worker_processes" and r["count"] > 1]
    if procs and procs[-1]["cores_busy"] < 0.75 * procs[-1]["count"]:
        line += (
            f". The machine gave {procs[-1]['loader']} only {procs[-1]['cores_busy']:.1f} "
            "cores (other processes used the rest): this run cannot show its scaling"
        )
    return line + "."


def conclusion(rows: list[dict], demand: list[dict], gil: dict) -> tuple[list[str], dict]:
    """Sentences on scaling and on the host cores the demand needs, and {rate: delivered}."""
    best = max(rows, key=lambda r: r["pairs_per_s"])
    lines = [_scaling_line(rows)]
    lo = 1 / max(1e-9, 1 - gil["gil_free_share"])
    lines.append(
        f"At least {gil['gil_free_share']:.0%} of one thread worker's CPU time is in "
        f"cv2.imdecode + zlib.decompress, which release the GIL: decode threads can reach >= "
        f"{lo:.1f}x one worker (Amdahl; numpy's casts and copies also release it but are not "
        "counted); worker processes are not bound by it."
    )
    enough = {}
    for d in demand:
        need = d["pairs_per_s_per_host"]
        enough[d["rate"]] = best["pairs_per_s"] >= need
        cores = ", ".join(f"{c} with {k}" for k, c in d["host_cores_by_loader"].items())
        lines.append(
            f"At {d['rate']} a v5e-8 host needs {need:.0f} pairs/s: {cores} (cores at "
            f"the CPU ms per pair measured here); {best['loader']} delivered "
            f"{best['pairs_per_s']:.0f} on this machine's {os.cpu_count()} CPUs."
        )
    return lines, enough


# -- main ------------------------------------------------------------------------------------
def demand_rows(points: list[tuple[int, float]], chips_per_host: int, roofline_fraction: float,
                loaders: list[dict]) -> list[dict]:  # fmt: skip
    """`tpu_demand` rows of each (pairs per chip, step ms) point, with the host cores each of
    `loaders` (benchmark rows) needs at its measured CPU s per pair."""
    out = []
    for pairs, step_ms in points:
        by_loader = [
            tpu_demand(step_ms=step_ms, pairs_per_chip=pairs, chips_per_host=chips_per_host,
                       roofline_fraction=roofline_fraction, cpu_s_per_pair=r["cpu_s_per_pair"])
            for r in loaders
        ]  # fmt: skip
        for i, row in enumerate(by_loader[0]):
            out.append({
                **{k: v for k, v in row.items() if k != "host_cores"},
                "rate": f"{pairs} pairs/chip, {row['rate']}",
                "pairs_per_chip": pairs,
                "step_ms": step_ms,
                "host_cores_by_loader": {r["loader"]: rs[i]["host_cores"]
                                         for r, rs in zip(loaders, by_loader, strict=True)},
            })  # fmt: skip
    return out


def _demand_points(text: str) -> list[tuple[int, float]]:
    try:
        return [(int(p.split(":")[0]), float(p.split(":")[1])) for p in text.split(",")]
    except (IndexError, ValueError) as err:
        raise argparse.ArgumentTypeError(
            f"--demand: expected PAIRS:STEP_MS,..., got {text!r}"
        ) from err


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
    parser.add_argument(
        "--warm-batches",
        type=int,
        default=12,
        help="untimed first batches (a worker fills its 2 x prefetch + 2 slots)",
    )
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="decode threads")
    parser.add_argument("--worker-processes", type=int, nargs="+", default=[1, 2],
                        help="ProcessPairLoader worker processes")  # fmt: skip
    parser.add_argument("--processes", type=int, default=2,
                        help="independent loader processes (control); 0 = skip")  # fmt: skip
    parser.add_argument("--demand", type=_demand_points, default="12:177.6,32:275.7",
                        help="PAIRS:STEP_MS per chip at the roofline, comma-separated")  # fmt: skip
    parser.add_argument("--batch", type=int, default=12, help="pairs per loader batch")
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
    unique = common.synthetic_records(data_cfg, args.unique)
    gen_ms = (time.perf_counter() - t0) / args.unique * 1e3
    raw_bytes = sum(np.asarray(v).nbytes for v in unique[0].values())
    maps_stored, maps_raw = map_bytes(unique)

    with tempfile.TemporaryDirectory(prefix="bench_data_shards_") as tmp_name:
        tmp = Path(tmp_name)
        rows, array_record = bench_formats(unique, args.records, args.reads, tmp)
        root = tmp / "shards"
        shards.write_shards(
            common.cycled(unique, args.loader_records), root, args.num_shards,
            crop_size=data_cfg.crop_size, max_symmetries=data_cfg.max_symmetries,
        )  # fmt: skip
        profile, faults = decode_profile(shards.ShardedPairSource(root), args.reads)
        shard_cfg = dataclasses.replace(data_cfg, source="shards", root=str(root))
        loader_rows, others = bench_loader(
            shard_cfg, args.batch, args.workers, args.worker_processes, args.processes,
            args.batches, args.warm_batches, args.rounds,
        )  # fmt: skip
        gil = gil_profile(shard_cfg, args.batch, max(2, args.batches // 3))

    one_thread = loader_rows[0]
    procs = [r for r in loader_rows if r["kind"] == "worker_processes"]
    demand = demand_rows(args.demand, args.chips_per_host, args.roofline_fraction,
                         [one_thread] + procs[-1:])  # fmt: skip
    loaded = others is not None and others > 0.25
    lines, enough = conclusion(loader_rows, demand, gil)
    machine = common.machine(
        with_jax=False,
        load_average_1min_at_start=load0,
        other_processes_cpus_busy=others,
        loaded=loaded,
    )
    _print_report(args, data_cfg, rows, raw_bytes, gen_ms, (profile, faults),
                  (maps_stored, maps_raw), loader_rows, demand, lines)  # fmt: skip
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
        "decode_profile": profile,
        "decode_page_faults_per_record": faults,
        "map_kib": {"stored": maps_stored / 1024, "raw": maps_raw / 1024},
        "loader": loader_rows,
        "gil_profile": gil,
        "demand": demand,
        "best_loader_delivers": enough,
    }
    print(json.dumps(result))


def _print_report(args, data_cfg, rows, raw_bytes, gen_ms, profile, maps, loader_rows, demand,
                  lines) -> None:  # fmt: skip
    print(f"{'format':<28}{'KiB/rec':>10}{'write ms':>10}{'fetch us':>10}{'decode ms':>11}")
    for name, size, write_ms, fetch_us, dec_ms in rows:
        print(f"{name:<28}{size / 1024:>10.1f}{write_ms:>10.2f}{fetch_us:>10.1f}{dec_ms:>11.2f}")
    print(f"raw record (uncompressed): {raw_bytes / 1024:.1f} KiB; synthetic generation "
          f"{gen_ms:.0f} ms / pair (image {data_cfg.synthetic.image_size})")  # fmt: skip
    print(f"masked float32 maps per record: {maps[0] / 1024:.1f} KiB stored (byte planes + zlib "
          f"level 1), {maps[1] / 1024:.1f} KiB raw")  # fmt: skip
    print()
    profile, faults = profile
    print("Decode profile (own CPU time of one shard record's decode in this process, largest "
          f"five; {faults:.0f} minor page faults per record)")  # fmt: skip
    for p in profile:
        print(f"  {p['call']:<40}{p['share']:>7.1%}{p['ms_per_record']:>8.2f} ms/record")
    print()
    print(
        f"Loader over {args.num_shards} shard files ({args.config} data settings: crop "
        f"{data_cfg.crop_size}, png rgb, {args.loader_records} records), batch {args.batch}, "
        f"{args.batches} batches after {args.warm_batches} untimed, median of {args.rounds} "
        "rounds; CPU = this process + its worker processes"
    )
    print(f"{'loader':<34}{'pairs/s':>9}{'CPU ms/pair':>13}{'cores busy':>12}{'x one':>8}")
    for r in loader_rows:
        print(f"{r['loader']:<34}{r['pairs_per_s']:>9.1f}{r['cpu_s_per_pair'] * 1e3:>13.2f}"
              f"{r['cores_busy']:>12.2f}{r['speedup']:>8.2f}")  # fmt: skip
    print()
    names = list(demand[0]["host_cores_by_loader"])
    print(f"TPU demand at roofline step times, {args.chips_per_host} chips per host; host cores "
          f"= ceil(pairs/s per host x CPU s per pair) with: {'; '.join(names)}")  # fmt: skip
    print(f"{'rate':<36}{'pairs/s/chip':>13}{'pairs/s/host':>14}{'cores':>12}")
    for d in demand:
        cores = " / ".join(str(c) for c in d["host_cores_by_loader"].values())
        print(f"{d['rate']:<36}{d['pairs_per_s_per_chip']:>13.1f}"
              f"{d['pairs_per_s_per_host']:>14.1f}{cores:>12}")  # fmt: skip
    print()
    for line in lines:
        print(line)


if __name__ == "__main__":
    main()
