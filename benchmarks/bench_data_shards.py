"""Pair-record shard formats: bytes per record, write and random-read (+ decode) time.

Compares the project's indexed memory-mapped shard (o2a_jax.data.shards; PNG or JPEG RGB, masked
float32 maps) with a per-record `np.savez_compressed` payload in the same container and, when
importable (e.g. `pip install --target DIR array_record` + PYTHONPATH=DIR), with ArrayRecord
holding the same encoded bytes. Records come from the synthetic generator at the default crop
size (192) and are cycled to `--records`.

    PYTHONPATH=/tmp/ar_target python benchmarks/bench_data_shards.py --records 512
"""

from __future__ import annotations

import argparse
import io
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from o2a_jax.data import shards
from o2a_jax.data.record import PAIR_FIELDS
from o2a_jax.data.synthetic.config import SyntheticConfig
from o2a_jax.data.synthetic.generator import SyntheticPairSource


def _records(n_unique: int) -> list[dict]:
    source = SyntheticPairSource(SyntheticConfig(image_size=256, num_pairs=n_unique), "train")
    return [source[i] for i in range(n_unique)]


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


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--records", type=int, default=512)
    parser.add_argument("--unique", type=int, default=16)
    parser.add_argument("--reads", type=int, default=400)
    args = parser.parse_args()
    t0 = time.perf_counter()
    unique = _records(args.unique)
    gen_ms = (time.perf_counter() - t0) / args.unique * 1e3
    records = [unique[i % len(unique)] for i in range(args.records)]
    raw_bytes = sum(np.asarray(v).nbytes for v in unique[0].values())
    rows, tmp = [], Path(tempfile.mkdtemp())
    crop, nsym = 192, unique[0]["sym_transforms"].shape[0]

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

        fetch_us, dec_ms = _time_reads(fetch, decode, len(records), args.reads)
        rows.append((f"o2a shard, {codec} rgb", path.stat().st_size / len(records), write_ms,
                     fetch_us, dec_ms))  # fmt: skip

    # npz payloads in the same container layout (bytes + offsets), memory-mapped.
    blobs = [_npz_bytes(r) for r in unique]
    t0 = time.perf_counter()
    payloads = [_npz_bytes(r) for r in records[:64]]
    npz_write_ms = (time.perf_counter() - t0) / 64 * 1e3
    sizes = [len(blobs[i % len(blobs)]) for i in range(args.records)]
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    npz_path = tmp / "npz.bin"
    with open(npz_path, "wb") as f:
        for i in range(args.records):
            f.write(blobs[i % len(blobs)])
    npz_mm = np.memmap(npz_path, np.uint8, "r")
    fetch_us, dec_ms = _time_reads(
        lambda i: npz_mm[offsets[i] : offsets[i + 1]], _npz_decode, args.records, args.reads
    )
    rows.append(("npz_compressed float32", float(np.mean(sizes)), npz_write_ms, fetch_us, dec_ms))
    del payloads

    array_record = "not installed"
    try:
        from array_record.python.array_record_module import ArrayRecordReader, ArrayRecordWriter
    except ImportError:
        ArrayRecordReader = None
    if ArrayRecordReader is not None:
        codecs = shards._codecs("png")
        encoded = [shards.encode_record(r, codecs) for r in unique]
        ar_path = tmp / "pairs.array_record"
        t0 = time.perf_counter()
        writer = ArrayRecordWriter(str(ar_path), "group_size:1")
        for i in range(args.records):
            writer.write(encoded[i % len(encoded)])
        writer.close()
        ar_write_ms = (time.perf_counter() - t0) / args.records * 1e3
        reader = ArrayRecordReader(str(ar_path))
        fetch_us, dec_ms = _time_reads(
            lambda i: reader.read([i])[0],
            lambda b: shards.decode_record(b, codecs, crop, nsym),
            args.records,
            args.reads,
        )
        rows.append(("ArrayRecord, same bytes", ar_path.stat().st_size / args.records,
                     ar_write_ms, fetch_us, dec_ms))  # fmt: skip
        array_record = "measured"

    print(f"{'format':<28}{'KiB/rec':>10}{'write ms':>10}{'fetch us':>10}{'decode ms':>11}")
    for name, size, write_ms, fetch_us, dec_ms in rows:
        print(f"{name:<28}{size / 1024:>10.1f}{write_ms:>10.2f}{fetch_us:>10.1f}{dec_ms:>11.2f}")
    print(f"raw record (uncompressed): {raw_bytes / 1024:.1f} KiB; synthetic generation "
          f"{gen_ms:.0f} ms / pair (image 256)")  # fmt: skip
    import jax

    print(f"machine: {platform.platform()}, {os.cpu_count()} CPUs, jax {jax.__version__}, "
          f"device {jax.devices()[0].platform}")  # fmt: skip
    result = {
        "records": args.records,
        "raw_kib": raw_bytes / 1024,
        "synthetic_ms_per_pair": gen_ms,
        "array_record": array_record,
        "formats": {
            name: {"kib": s / 1024, "write_ms": w, "fetch_us": f, "decode_ms": d}
            for name, s, w, f, d in rows
        },
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
