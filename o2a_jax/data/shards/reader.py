"""Reading shard files: `ShardReader` (one memory-mapped file) and `ShardedPairSource` (the
records of several files as one random-access pair source, e.g. a folder of several sources'
shards; `counts` gives the records per source prefix)."""

from __future__ import annotations

import json
import mmap
import struct
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..record import PAIR_FIELDS
from .format import (
    FORMAT_VERSION,
    INDEX_MAGIC,
    MAGIC,
    SUFFIX,
    ShardFormatError,
    decode_record,
    shard_prefix,
)


class ShardReader:
    """Random access to the records of one shard file (memory-mapped; thread-safe reads)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise ShardFormatError(f"{self.path}: missing; expected a pair shard file")
        with open(self.path, "rb") as f:
            self._mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        mm = self._mm
        if len(mm) < 16 + 24 or mm[:8] != MAGIC:
            raise ShardFormatError(f"{self.path}: not an o2a pair shard (bad magic)")
        version, header_len = struct.unpack_from("<II", mm, 8)
        if version != FORMAT_VERSION:
            raise ShardFormatError(
                f"{self.path}: shard format version {version}, this code reads version "
                f"{FORMAT_VERSION}; rewrite them with `python -m o2a_jax.data.shards_cli write`"
            )
        self.header = json.loads(bytes(mm[16 : 16 + header_len]))
        if mm[-8:] != INDEX_MAGIC:
            raise ShardFormatError(f"{self.path}: truncated shard (no index at the end)")
        (count,) = struct.unpack_from("<Q", mm, len(mm) - 16)
        start = len(mm) - 16 - 8 * (count + 1)
        self._offsets = np.frombuffer(mm, "<u8", count + 1, start)
        if self.header.get("codecs", {}).keys() != PAIR_FIELDS.keys():
            raise ShardFormatError(
                f"{self.path}: fields {sorted(self.header.get('codecs', {}))} differ from the "
                f"pair-record contract {sorted(PAIR_FIELDS)}"
            )
        self.crop_size = int(self.header["crop_size"])
        self.max_symmetries = int(self.header["max_symmetries"])

    def __len__(self) -> int:
        return len(self._offsets) - 1

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        if not 0 <= index < len(self):
            raise IndexError(f"{self.path}: record {index} out of range [0, {len(self)})")
        lo, hi = int(self._offsets[index]), int(self._offsets[index + 1])
        return decode_record(
            memoryview(self._mm)[lo:hi], self.header["codecs"], self.crop_size, self.max_symmetries
        )


class ShardedPairSource:
    """Random access over the records of several shard files (global index = shard order).

    Args:
      paths: shard files, or one folder (every `*.o2ashard` in it, sorted by name).
    All shards must share crop size and symmetry count (ShardFormatError naming the file).
    """

    def __init__(self, paths: str | Path | Sequence[str | Path]) -> None:
        if isinstance(paths, str | Path) and Path(paths).is_dir():
            files = sorted(Path(paths).glob(f"*{SUFFIX}"))
            if not files:
                raise ShardFormatError(f"{paths}: no *{SUFFIX} shard files")
        elif isinstance(paths, str | Path):
            files = [Path(paths)]
        else:
            files = [Path(p) for p in paths]
        self.shards = [ShardReader(p) for p in files]
        first = self.shards[0]
        for shard in self.shards[1:]:
            if (shard.crop_size, shard.max_symmetries) != (first.crop_size, first.max_symmetries):
                raise ShardFormatError(
                    f"{shard.path}: crop_size {shard.crop_size} / max_symmetries "
                    f"{shard.max_symmetries} differ from {first.path} ({first.crop_size} / "
                    f"{first.max_symmetries})"
                )
        self.crop_size, self.max_symmetries = first.crop_size, first.max_symmetries
        self._starts = np.cumsum([0] + [len(s) for s in self.shards])

    @property
    def counts(self) -> dict[str, int]:
        """{source prefix (`shard_prefix`): records}, in file order."""
        out: dict[str, int] = {}
        for shard in self.shards:
            key = shard_prefix(shard.path)
            out[key] = out.get(key, 0) + len(shard)
        return out

    def __len__(self) -> int:
        return int(self._starts[-1])

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        if not 0 <= index < len(self):
            raise IndexError(f"shard source: index {index} out of range [0, {len(self)})")
        shard = int(np.searchsorted(self._starts, index, side="right")) - 1
        return self.shards[shard][index - int(self._starts[shard])]
