"""Writing shard files: `ShardWriter` (one file, streamed) and `write_shards` (a source's
records split into contiguous ranges over several files, with a manifest; resumable, and run one
shard range per process side by side)."""

from __future__ import annotations

import json
import logging
import os
import struct
import tempfile
import time
from collections import Counter
from datetime import timedelta
from pathlib import Path

import numpy as np

from ..record import validate_pair_record
from ..skips import SampleSkipped, SkipCounter
from .format import (
    FORMAT_VERSION,
    INDEX_MAGIC,
    MAGIC,
    RGB_CODECS,
    SUFFIX,
    ShardFormatError,
    encode_record,
    field_codecs,
    shard_name,
    shard_prefix,
)

log = logging.getLogger(__name__)


def _check_codec(rgb_codec: str) -> None:
    if rgb_codec not in RGB_CODECS:
        raise ValueError(f"rgb_codec: expected one of {RGB_CODECS}, got {rgb_codec!r}")


class ShardWriter:
    """Streams pair records into one shard file (`add`, then `close`; a context manager)."""

    def __init__(
        self,
        path: str | Path,
        *,
        crop_size: int,
        max_symmetries: int,
        rgb_codec: str = "png",
        jpeg_quality: int = 95,
        metadata: dict | None = None,
    ) -> None:
        _check_codec(rgb_codec)
        self.path = Path(path)
        self.crop_size, self.max_symmetries = crop_size, max_symmetries
        self.codecs = field_codecs(rgb_codec)
        self.jpeg_quality = jpeg_quality
        header = {
            "format_version": FORMAT_VERSION,
            "crop_size": crop_size,
            "max_symmetries": max_symmetries,
            "codecs": self.codecs,
            "metadata": metadata or {},
        }
        blob = json.dumps(header, sort_keys=True).encode()
        self._file = open(self.path, "wb")
        self._file.write(MAGIC + struct.pack("<II", FORMAT_VERSION, len(blob)) + blob)
        self._offsets = [self._file.tell()]

    def add(self, record: dict[str, np.ndarray]) -> None:
        """Append one record (validated against the shard's crop size / symmetry count)."""
        validate_pair_record(record, crop_size=self.crop_size, max_symmetries=self.max_symmetries)
        self._file.write(encode_record(record, self.codecs, self.jpeg_quality))
        self._offsets.append(self._file.tell())

    def __len__(self) -> int:
        return len(self._offsets) - 1

    def close(self) -> None:
        """Write the index and close the file."""
        if self._file.closed:
            return
        count = len(self._offsets) - 1
        self._file.write(np.asarray(self._offsets, "<u8").tobytes())
        self._file.write(struct.pack("<Q", count) + INDEX_MAGIC)
        self._file.close()

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


PARTS_SUFFIX = ".parts"
"""`{prefix}.parts/`: a conversion's `run.json`, shards being written, finished shards' counts
(training never reads it; once the manifest exists it may be deleted)."""


class ConversionRefused(ShardFormatError):
    """`write_shards` refused: a shard range outside num_shards, arguments other than those of
    the partial run in the folder, or an output that exists already (never overwritten)."""


def write_shards(
    source,
    out_dir: str | Path,
    num_shards: int,
    *,
    crop_size: int,
    max_symmetries: int,
    max_pairs: int = 0,
    rgb_codec: str = "png",
    jpeg_quality: int = 95,
    metadata: dict | None = None,
    prefix: str = "pairs",
    shards: tuple[int, int] | None = None,
    progress_every_s: float = 5.0,
) -> dict | None:
    """Write `source[0..n)` (n = len or max_pairs) into `num_shards` files of contiguous ranges.

    Files are `{prefix}-IIIII-of-NNNNN.o2ashard`. `shards` = (start, stop): the shards this
    call writes (default all), so one process per range can run side by side (ranges must not
    overlap while they run); together they write what one call writes, bitwise.
    Resumable: `{prefix}.parts/` holds the arguments (`run.json`, written by the first call),
    each shard while it is written (renamed into `out_dir` only when complete) and each finished
    shard's counts. A call with the same arguments keeps the finished shards untouched and
    rewrites the others; the call that finds all shards complete writes `{prefix}.manifest.json`
    (counts, skips, format version, metadata; the same whichever call writes it) and returns
    it, any other returns None. Shards of several sources share a folder under different
    prefixes. Refused (ConversionRefused): a range outside [0, num_shards), arguments that
    differ from `run.json`'s, shards of this prefix without a `run.json`, an existing manifest.
    Skipped samples (SampleSkipped) are counted and left out. Progress (pairs done / to do,
    rate, ETA) is logged at most every `progress_every_s` seconds, and at the end.
    """
    if num_shards < 1:
        raise ValueError(f"num_shards: expected >= 1, got {num_shards}")
    if not prefix or "/" in prefix or prefix.startswith("."):
        raise ValueError(f"prefix: expected a plain file-name prefix, got {prefix!r}")
    _check_codec(rgb_codec)  # before run.json records it
    start, stop = check_shard_range(shards, num_shards)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    n = len(source) if not max_pairs else min(max_pairs, len(source))
    run = {
        "format_version": FORMAT_VERSION,
        "prefix": prefix,
        "num_shards": num_shards,
        "source_pairs": len(source),
        "pairs_requested": n,
        "crop_size": crop_size,
        "max_symmetries": max_symmetries,
        "rgb_codec": rgb_codec,
        "jpeg_quality": jpeg_quality,
        "metadata": metadata or {},
    }
    parts = _claim(out_dir, json.loads(json.dumps(run)))
    todo = [s for s in range(start, stop) if not (out_dir / _name(run, s)).exists()]
    label = f"{prefix} shards {start}:{stop} of {num_shards}"
    log.info("%s: %d complete (kept), %d to write", label, stop - start - len(todo), len(todo))
    progress = _Progress(label, sum(len(_pairs(run, s)) for s in todo), progress_every_s)
    skipped = SkipCounter()
    for s in todo:
        _write_shard(source, run, s, out_dir, parts, progress, skipped)
    if todo:
        progress.finish()
        log.info("%s: %s", label, skipped.summary("pairs"))
    return _finish(out_dir, parts, run)


def check_shard_range(shards: tuple[int, int] | None, num_shards: int) -> tuple[int, int]:
    """(start, stop) of a shard range (None: all shards); ConversionRefused unless
    0 <= start < stop <= num_shards."""
    start, stop = shards if shards is not None else (0, num_shards)
    if not 0 <= start < stop <= num_shards:
        raise ConversionRefused(
            f"shard range {start}:{stop}: expected START:STOP with 0 <= START < STOP <= "
            f"num_shards ({num_shards})"
        )
    return start, stop


def _name(run: dict, s: int) -> str:
    return shard_name(s, run["num_shards"], run["prefix"])


def _pairs(run: dict, s: int) -> range:
    """The source indices of shard `s`: contiguous, [s n / N, (s + 1) n / N)."""
    n, count = run["pairs_requested"], run["num_shards"]
    return range(s * n // count, (s + 1) * n // count)


def _claim(out_dir: Path, run: dict) -> Path:
    """The run's parts folder; its `run.json` is created once (atomically: ranges started
    together agree on one) and every later call must match it (ConversionRefused)."""
    prefix = run["prefix"]
    manifest = out_dir / f"{prefix}.manifest.json"
    parts = out_dir / f"{prefix}{PARTS_SUFFIX}"
    taken = sorted(p.name for p in out_dir.glob(f"*{SUFFIX}") if shard_prefix(p) == prefix)
    if manifest.exists() or (taken and not (parts / "run.json").exists()):
        why = "complete" if manifest.exists() else f"no {parts.name}/run.json to resume"
        raise ConversionRefused(
            f"{out_dir}: shards with prefix {prefix!r} exist already ({taken[:3] or 'manifest'}; "
            f"{why}); choose another prefix (--prefix) or folder"
        )
    parts.mkdir(exist_ok=True)
    _create_once(parts / "run.json", json.dumps(run, indent=2, sort_keys=True))
    changed = _differences(json.loads((parts / "run.json").read_text()), run)
    if changed:
        raise ConversionRefused(
            f"{out_dir}: a partial conversion with prefix {prefix!r} was started with other "
            f"arguments ({'; '.join(changed)}); rerun it with its arguments, or delete "
            f"{parts.name}/ and its shards to start over"
        )
    stray = sorted(set(taken) - {_name(run, s) for s in range(run["num_shards"])})
    if stray:
        raise ConversionRefused(f"{out_dir}: shards {stray[:3]} are not of this conversion")
    return parts


def _differences(old, new, path: str = "") -> list[str]:
    """'key: old (partial run) vs new (this call)' for every leaf where two JSON trees differ."""
    if isinstance(old, dict) and isinstance(new, dict):
        return [
            line
            for key in sorted(old.keys() | new.keys())
            for line in _differences(old.get(key), new.get(key), f"{path}{key}.")
        ]
    return [] if old == new else [f"{path[:-1]}: {old!r} (partial run) vs {new!r} (this call)"]


def _temp_text(folder: Path, text: str) -> Path:
    """A new file in `folder` holding `text`, flushed to disk (to be linked or renamed)."""
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    return Path(tmp)


def _create_once(path: Path, text: str) -> None:
    """Create `path` holding `text` unless it exists (a hard link: never half-written)."""
    tmp = _temp_text(path.parent, text)
    try:
        os.link(tmp, path)
    except FileExistsError:
        pass
    finally:
        tmp.unlink()


def _replace_text(path: Path, text: str) -> None:
    os.replace(_temp_text(path.parent, text), path)


def _write_shard(source, run, s, out_dir, parts, progress, skipped: SkipCounter) -> None:
    """Shard `s` into `parts/<name>.partial`; its counts to `parts/<name>.json`, then the
    shard renamed into `out_dir` (a shard under its final name is complete)."""
    name = _name(run, s)
    partial, t0, skips = parts / f"{name}.partial", time.perf_counter(), Counter()
    with ShardWriter(
        partial,
        crop_size=run["crop_size"],
        max_symmetries=run["max_symmetries"],
        rgb_codec=run["rgb_codec"],
        jpeg_quality=run["jpeg_quality"],
        metadata=run["metadata"],
    ) as writer:
        for i in _pairs(run, s):
            try:
                writer.add(source[i])
            except SampleSkipped as err:
                skips[err.reason] += 1
                skipped.add(err.reason, f"pair {i}: {err.detail}")
            progress.step()
    with open(partial, "rb") as f:
        os.fsync(f.fileno())
    stats = {
        "file": name,
        "records": len(writer),
        "bytes": partial.stat().st_size,
        "skips": dict(sorted(skips.items())),
        "seconds": round(time.perf_counter() - t0, 3),
    }
    _replace_text(parts / f"{name}.json", json.dumps(stats, indent=2))
    os.replace(partial, out_dir / name)
    log.info("wrote %s (%d records)", out_dir / name, len(writer))


def _finish(out_dir: Path, parts: Path, run: dict) -> dict | None:
    """The manifest, written when every shard is complete (else None)."""
    names = [_name(run, s) for s in range(run["num_shards"])]
    missing = [name for name in names if not (out_dir / name).exists()]
    if missing:
        log.info(
            "%s: %d of %d shards complete; the call completing the last shard writes the manifest",
            run["prefix"], len(names) - len(missing), len(names),
        )  # fmt: skip
        return None
    stats = [json.loads((parts / f"{name}.json").read_text()) for name in names]
    skips = SkipCounter()
    for entry in stats:
        skips.update(entry["skips"])
    manifest = {
        "format_version": run["format_version"],
        "pairs_requested": run["pairs_requested"],
        "records": sum(entry["records"] for entry in stats),
        "skips": skips.as_dict(),
        "shards": [{k: entry[k] for k in ("file", "records", "bytes")} for entry in stats],
        "rgb_codec": run["rgb_codec"],
        "metadata": run["metadata"],
        "prefix": run["prefix"],
    }
    _replace_text(out_dir / f"{run['prefix']}.manifest.json", json.dumps(manifest, indent=2))
    log.info("%s: all %d shards complete, %s", run["prefix"], len(names), skips.summary("pairs"))
    return manifest


class _Progress:
    """Logs `done/total` pairs, rate and ETA at most every `every_s` seconds, and at the end."""

    def __init__(self, label: str, total: int, every_s: float) -> None:
        self.label, self.total, self.every_s, self.done = label, total, every_s, 0
        self.t0 = self.last = time.monotonic()

    def step(self) -> None:
        self.done += 1
        now = time.monotonic()
        if now - self.last >= self.every_s:
            self.last = now
            self._log(now)

    def finish(self) -> None:
        self._log(time.monotonic())

    def _log(self, now: float) -> None:
        rate = self.done / max(now - self.t0, 1e-9)
        eta = timedelta(seconds=round((self.total - self.done) / rate)) if rate else "-"
        log.info(
            "%s: %d/%d pairs (%.0f%%), %.1f pairs/s, ETA %s",
            self.label, self.done, self.total, 100.0 * self.done / max(self.total, 1), rate, eta,
        )  # fmt: skip
