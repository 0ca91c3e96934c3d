"""Reading shard files: `ShardReader` (one memory-mapped file) and `ShardedPairSource` (the
records of several files as one random-access pair source, e.g. a folder of several sources'
shards; `counts` gives the records per source prefix).

`query_input="latents"` (`data.query_input`): records carry `query_latent` from the shard's
query-latent sidecar (o2a_jax.data.shards.latents) in place of `query_rgb`, whose PNG is then
never decoded; a shard without a complete sidecar is refused when the reader opens.
"""

from __future__ import annotations

import json
import mmap
import struct
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..record import PAIR_FIELDS, QUERY_INPUTS, QUERY_LATENT
from .format import (
    FORMAT_VERSION,
    INDEX_MAGIC,
    MAGIC,
    SUFFIX,
    ShardFormatError,
    decode_record,
    shard_prefix,
)
from .latents import LatentSidecar, LatentSidecarError, check_latent_weights

_RGB_ONLY = frozenset(PAIR_FIELDS) - {"query_rgb"}


class ShardReader:
    """Random access to the records of one shard file (memory-mapped; thread-safe reads).

    `query_input`: "rgb" (records as written) or "latents" (records with `query_latent` from
    the complete sidecar `latents.sidecar_path(path)`, no `query_rgb`; LatentSidecarError
    naming the shard and the command that writes it when there is none).
    Pickled (worker processes, o2a_jax.data.worker_loader) as its path and query input, and
    re-opened, its header and sidecar checked again, where it is unpickled.
    """

    _REOPENED = frozenset(
        {"path", "query_input", "_mm", "header", "_offsets", "crop_size", "max_symmetries",
         "latents"}
    )  # fmt: skip
    """The attributes `__init__` re-creates from (path, query_input); any other must be None."""

    def __init__(self, path: str | Path, query_input: str = "rgb") -> None:
        if query_input not in QUERY_INPUTS:
            raise ValueError(f"query_input: expected one of {QUERY_INPUTS}, got {query_input!r}")
        self.path, self.query_input = Path(path), query_input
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
                f"{FORMAT_VERSION}; rewrite them with `python -m o2a_jax.cli.shards write`"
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
        self.latents = LatentSidecar(self) if query_input == "latents" else None
        if self.latents is not None and self.latents.header.crop_size != self.crop_size:
            raise LatentSidecarError(
                f"{self.latents.path}: crop_size {self.latents.header.crop_size}, the shard's is "
                f"{self.crop_size}"
            )

    def __reduce__(self) -> tuple:
        """(class, (path, query_input)); TypeError naming any state a re-opened reader lacks
        rather than sending the reader without it."""
        unknown = sorted(
            k for k, v in vars(self).items() if k not in self._REOPENED and v is not None
        )
        if unknown:
            raise TypeError(
                f"{self.path}: ShardReader state {unknown} cannot be sent to worker processes "
                "(a reader is re-opened from its path and query input only)"
            )
        return type(self), (str(self.path), self.query_input)

    def __len__(self) -> int:
        return len(self._offsets) - 1

    def index_bytes(self) -> bytes:
        """The raw record index (offsets) of the file: identifies its content cheaply."""
        return self._offsets.tobytes()

    def _decode(self, index: int, skip: frozenset[str]) -> dict[str, np.ndarray]:
        if not 0 <= index < len(self):
            raise IndexError(f"{self.path}: record {index} out of range [0, {len(self)})")
        lo, hi = int(self._offsets[index]), int(self._offsets[index + 1])
        return decode_record(
            memoryview(self._mm)[lo:hi],
            self.header["codecs"],
            self.crop_size,
            self.max_symmetries,
            skip=skip,
        )

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        if self.latents is None:
            return self._decode(index, frozenset())
        record = self._decode(index, frozenset({"query_rgb"}))
        record[QUERY_LATENT] = self.latents[index]
        return record

    def query_rgb(self, index: int) -> np.ndarray:
        """(H, W, 3) float32 query crop of record `index` (no other field decoded)."""
        return self._decode(index, _RGB_ONLY)["query_rgb"]


class ShardedPairSource:
    """Random access over the records of several shard files (global index = shard order).

    Args:
      paths: shard files, or one folder (every `*.o2ashard` in it, sorted by name).
      query_input: "rgb" or "latents" (see `ShardReader`); under "latents" every shard needs
        its sidecar (one LatentSidecarError listing the shards without one) and all sidecars
        must come from the same VAE weights.
    All shards must share crop size and symmetry count (ShardFormatError naming the file).
    """

    def __init__(self, paths: str | Path | Sequence[str | Path], query_input: str = "rgb") -> None:
        if isinstance(paths, str | Path) and Path(paths).is_dir():
            files = sorted(Path(paths).glob(f"*{SUFFIX}"))
            if not files:
                raise ShardFormatError(f"{paths}: no *{SUFFIX} shard files")
        elif isinstance(paths, str | Path):
            files = [Path(paths)]
        else:
            files = [Path(p) for p in paths]
        if query_input == "latents":
            self.shards = _open_with_latents(files)
        else:
            self.shards = [ShardReader(p, query_input) for p in files]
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
    def sidecars(self) -> list[LatentSidecar]:
        """The query-latent sidecars of the shards (empty under query_input "rgb")."""
        return [s.latents for s in self.shards if s.latents is not None]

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


def _open_with_latents(files: Sequence[Path]) -> list[ShardReader]:
    """Readers with sidecars; one error listing every shard without a usable sidecar, and the
    sidecars must share their VAE fingerprint and encoder dtypes."""
    readers, problems = [], []
    for path in files:
        try:
            readers.append(ShardReader(path, "latents"))
        except LatentSidecarError as err:
            problems.append(str(err))
    if problems:
        more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
        raise LatentSidecarError(
            f"{len(problems)} of {len(files)} shards cannot be read with query latents: "
            + "; ".join(problems[:3])
            + more
        )
    first = readers[0].latents
    check_latent_weights(
        [r.latents for r in readers[1:]],
        first.header.vae_fingerprint,
        first.header.encoder,
        whose=f"the VAE of {first.path}",
    )
    return readers
