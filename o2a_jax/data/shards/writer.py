"""Writing shard files: `ShardWriter` (one file, streamed) and `write_shards` (a source's
records split into contiguous ranges over several files, with a manifest)."""

from __future__ import annotations

import json
import logging
import struct
import time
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
        if rgb_codec not in RGB_CODECS:
            raise ValueError(f"rgb_codec: expected one of {RGB_CODECS}, got {rgb_codec!r}")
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
) -> dict:
    """Write `source[0..n)` (n = len or max_pairs) into `num_shards` files of contiguous ranges.

    Files are `{prefix}-IIIII-of-NNNNN.o2ashard`; `{prefix}.manifest.json` (counts, skips,
    format version, metadata) goes next to them and is returned. Shards of several sources
    share a folder under different prefixes; existing files of this prefix are never
    overwritten (ShardFormatError naming them).
    Skipped samples (SampleSkipped) are counted and left out.
    """
    if num_shards < 1:
        raise ValueError(f"num_shards: expected >= 1, got {num_shards}")
    if not prefix or "/" in prefix or prefix.startswith("."):
        raise ValueError(f"prefix: expected a plain file-name prefix, got {prefix!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    taken = sorted(p.name for p in out_dir.glob(f"*{SUFFIX}") if shard_prefix(p) == prefix)
    if taken or (out_dir / f"{prefix}.manifest.json").exists():
        raise ShardFormatError(
            f"{out_dir}: shards with prefix {prefix!r} exist already ({taken[:3] or 'manifest'}); "
            "choose another prefix (--prefix) or folder"
        )
    n = len(source) if not max_pairs else min(max_pairs, len(source))
    skipped = SkipCounter()
    files, t0 = [], time.perf_counter()
    for s in range(num_shards):
        path = out_dir / shard_name(s, num_shards, prefix)
        with ShardWriter(
            path,
            crop_size=crop_size,
            max_symmetries=max_symmetries,
            rgb_codec=rgb_codec,
            jpeg_quality=jpeg_quality,
            metadata=metadata,
        ) as writer:
            for i in range(s * n // num_shards, (s + 1) * n // num_shards):
                try:
                    writer.add(source[i])
                except SampleSkipped as err:
                    skipped.add(err.reason, f"pair {i}: {err.detail}")
        files.append({"file": path.name, "records": len(writer), "bytes": path.stat().st_size})
        log.info("wrote %s (%d records)", path, len(writer))
    manifest = {
        "format_version": FORMAT_VERSION,
        "pairs_requested": n,
        "records": sum(f["records"] for f in files),
        "skips": skipped.as_dict(),
        "shards": files,
        "rgb_codec": rgb_codec,
        "seconds": round(time.perf_counter() - t0, 3),
        "metadata": metadata or {},
    }
    manifest["prefix"] = prefix
    (out_dir / f"{prefix}.manifest.json").write_text(json.dumps(manifest, indent=2))
    log.info(skipped.summary("pairs"))
    return manifest
