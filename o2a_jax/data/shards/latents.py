"""Query-latent sidecars: each shard's query VAE latents, computed once, stored beside it.

The frozen VAE encoder's latent of a query crop (`One2Any.encode_query`: the latent mean after
quant_conv, deterministic) is a pure function of the pair record when augmentation is off, so
`o2a-shards latents` (`LATENTS_COMMAND`) stores it and `data.query_input = "latents"` trains
from it without running the VAE or decoding the query PNG.

File `<shard>.o2ashard.latents` (all integers little-endian):

    b"O2ALATNT" | uint32 version | uint32 n | header JSON (n bytes, space-padded so the rows
    start at a multiple of 64) | float32 rows (records, h, w, c), record order of the shard

Header: `records`, `crop_size`, `latent_shape` (h, w, c), `vae_fingerprint` (`vae_fingerprint`
of the weights that wrote it), `encoder` (the compute / activation dtypes it ran in) and `shard`
(`shard_identity`: name, bytes, records, a hash of the record index, so a rewritten shard's
stale sidecar is refused). The rows are appended to `<...>.latents.partial` and flushed as
they are computed; a rerun continues after the last complete row of a partial file written
with the same header (another header is refused) and the file is renamed to its final name
only when every row is there, so a half-written sidecar is never read as complete.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import struct
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .format import ShardFormatError

log = logging.getLogger(__name__)

MAGIC = b"O2ALATNT"
LATENT_VERSION = 1
SUFFIX = ".latents"
PARTIAL_SUFFIX = ".latents.partial"
LATENTS_COMMAND = "o2a-shards latents --config CONFIG --init-from WEIGHTS SHARDS"
"""The command that writes the sidecars (`python -m o2a_jax.cli.shards latents ...`)."""
_ALIGN = 64


class LatentSidecarError(ShardFormatError):
    """A query-latent sidecar is missing, incomplete, stale or written with other weights."""


def sidecar_path(shard: str | Path) -> Path:
    """The complete sidecar of shard file `shard`."""
    shard = Path(shard)
    return shard.with_name(shard.name + SUFFIX)


def partial_path(shard: str | Path) -> Path:
    """The sidecar of `shard` while it is being written."""
    shard = Path(shard)
    return shard.with_name(shard.name + PARTIAL_SUFFIX)


def vae_fingerprint(vae_params: Mapping[str, Any]) -> str:
    """ "sha256:<hex>" of the `vae` parameter tree: every leaf's path, dtype, shape and bytes
    (little-endian, sorted by path). Host arrays (numpy, or fully addressable jax arrays)."""
    digest = hashlib.sha256()

    def visit(prefix: str, node: Any) -> None:
        if isinstance(node, Mapping):
            for key in sorted(node):
                visit(f"{prefix}/{key}", node[key])
            return
        value = np.asarray(node)
        value = value.astype(value.dtype.newbyteorder("<"), copy=False)
        digest.update(f"{prefix}|{value.dtype.str}|{value.shape}|".encode())
        digest.update(np.ascontiguousarray(value).tobytes())

    visit("vae", vae_params)
    return "sha256:" + digest.hexdigest()


def shard_identity(reader) -> dict[str, Any]:
    """{name, bytes, records, index_sha256} of a `ShardReader`'s file (what a sidecar is for)."""
    return {
        "name": reader.path.name,
        "bytes": reader.path.stat().st_size,
        "records": len(reader),
        "index_sha256": hashlib.sha256(reader.index_bytes()).hexdigest(),
    }


@dataclass(frozen=True)
class LatentHeader:
    """What a sidecar holds and what wrote it (see the module docstring)."""

    records: int
    crop_size: int
    latent_shape: tuple[int, int, int]
    vae_fingerprint: str
    encoder: dict[str, str]
    shard: dict[str, Any]

    @property
    def row_bytes(self) -> int:
        return 4 * int(np.prod(self.latent_shape))

    def encode(self) -> bytes:
        """MAGIC | version | length | JSON padded so the rows start at a multiple of 64."""
        body = dict(asdict(self), format_version=LATENT_VERSION)
        blob = json.dumps(body, sort_keys=True).encode()
        pad = -(len(MAGIC) + 8 + len(blob)) % _ALIGN
        blob += b" " * pad
        return MAGIC + struct.pack("<II", LATENT_VERSION, len(blob)) + blob

    def differences(self, other: LatentHeader) -> list[str]:
        """Names of the fields in which `other` differs from this header."""
        mine, theirs = asdict(self), asdict(other)
        return [k for k in mine if mine[k] != theirs[k]]


def read_header(path: Path) -> tuple[LatentHeader, int]:
    """(header, byte offset of row 0) of a (complete or partial) sidecar file."""
    with open(path, "rb") as f:
        head = f.read(len(MAGIC) + 8)
        if len(head) < len(MAGIC) + 8 or head[: len(MAGIC)] != MAGIC:
            raise LatentSidecarError(f"{path}: not a query-latent sidecar (bad magic)")
        version, length = struct.unpack_from("<II", head, len(MAGIC))
        if version != LATENT_VERSION:
            raise LatentSidecarError(
                f"{path}: sidecar version {version}, this code reads {LATENT_VERSION}; delete it "
                f"and rerun `{LATENTS_COMMAND}`"
            )
        blob = f.read(length)
    body = json.loads(blob)
    body.pop("format_version")
    body["latent_shape"] = tuple(body["latent_shape"])
    return LatentHeader(**body), len(MAGIC) + 8 + length


class LatentSidecar:
    """The complete query-latent sidecar of one shard (memory-mapped, read-only).

    Raises LatentSidecarError naming the shard and `LATENTS_COMMAND` when the sidecar is
    missing (or only partly written), truncated, or written for another version of the shard.
    """

    def __init__(self, reader) -> None:
        path = sidecar_path(reader.path)
        if not path.is_file():
            partial = (
                " (only partly written: rerun to finish it)"
                if partial_path(reader.path).exists()
                else ""
            )
            raise LatentSidecarError(
                f"{reader.path}: no query latents ({path.name}){partial}; "
                f"data.query_input='latents' needs them, write them with `{LATENTS_COMMAND}`"
            )
        self.path = path
        self.header, start = read_header(path)
        identity = shard_identity(reader)
        if self.header.shard != identity:
            raise LatentSidecarError(
                f"{path}: written for another version of {reader.path.name} "
                f"({self.header.shard} vs {identity}); delete it and rerun `{LATENTS_COMMAND}`"
            )
        expected = start + self.header.records * self.header.row_bytes
        if path.stat().st_size != expected:
            raise LatentSidecarError(
                f"{path}: {path.stat().st_size} bytes, expected {expected} "
                f"({self.header.records} rows); delete it and rerun `{LATENTS_COMMAND}`"
            )
        shape = (self.header.records, *self.header.latent_shape)
        self._rows = np.memmap(path, "<f4", mode="r", offset=start, shape=shape)

    def __len__(self) -> int:
        return self.header.records

    def __getitem__(self, index: int) -> np.ndarray:
        """(h, w, c) float32 latent of record `index`."""
        return np.array(self._rows[index], np.float32)


class _PartialWriter:
    """Appends rows to a shard's partial sidecar, continuing a compatible one."""

    def __init__(self, shard: Path, header: LatentHeader) -> None:
        self.path, self.final, self.header = partial_path(shard), sidecar_path(shard), header
        self.done = 0
        if self.path.exists():
            old, start = read_header(self.path)
            changed = old.differences(header)
            if changed:
                raise LatentSidecarError(
                    f"{self.path}: a partial sidecar written with a different {changed} "
                    f"(e.g. vae_fingerprint {old.vae_fingerprint} vs {header.vae_fingerprint}); "
                    "refusing to extend it: delete it to start over with these weights"
                )
            self.done = min((self.path.stat().st_size - start) // header.row_bytes, old.records)
            self._file = open(self.path, "r+b")
            self._file.truncate(start + self.done * header.row_bytes)  # drop a torn last row
            self._file.seek(0, os.SEEK_END)
        else:
            self._file = open(self.path, "wb")
            self._file.write(header.encode())
            self._file.flush()

    def append(self, rows: np.ndarray) -> None:
        want = self.header.latent_shape
        if rows.ndim != 4 or tuple(rows.shape[1:]) != want:
            raise ValueError(f"latent rows: expected (k, {', '.join(map(str, want))}), got "
                             f"{rows.shape}")  # fmt: skip
        self._file.write(np.ascontiguousarray(rows, "<f4").tobytes())
        self._file.flush()
        self.done += len(rows)

    def finish(self) -> None:
        """Close; rename to the final name when every row is written."""
        os.fsync(self._file.fileno())
        self._file.close()
        if self.done == self.header.records:
            os.replace(self.path, self.final)


Encoder = Callable[[np.ndarray], np.ndarray]
"""(k, H, W, 3) float32 query crops in [0, 1] -> (k, h, w, c) float32 latents."""


@dataclass(frozen=True)
class EncoderInfo:
    """What identifies the latents an encoder computes: its weights' fingerprint, the dtypes it
    runs in, the latent shape of a crop, and how many crops it takes per call."""

    fingerprint: str
    dtypes: dict[str, str]
    latent_shape: Callable[[int], tuple[int, int, int]]
    batch_size: int


def write_query_latents(
    shards: Sequence[Any], encode: Encoder, info: EncoderInfo, *, log_every_s: float = 10.0
) -> dict[str, Any]:
    """Write (or finish) the sidecar of every `ShardReader` in `shards` with `encode`.

    A complete sidecar with the same header is kept; one with another header (other weights, a
    rewritten shard) is refused (LatentSidecarError: delete it first); a partial one is
    continued after its last complete row. Progress (records done, rate, ETA) is logged at
    least every `log_every_s` seconds and at the end of each shard.
    Returns {"shards", "written", "kept", "records_encoded", "seconds"}.
    """
    total = sum(len(s) for s in shards)
    summary = {"shards": len(shards), "written": 0, "kept": 0, "records_encoded": 0}
    t0 = last_log = time.perf_counter()
    seen = 0
    for number, reader in enumerate(shards, 1):
        header = LatentHeader(
            records=len(reader),
            crop_size=reader.crop_size,
            latent_shape=tuple(info.latent_shape(reader.crop_size)),
            vae_fingerprint=info.fingerprint,
            encoder=dict(info.dtypes),
            shard=shard_identity(reader),
        )
        if _complete_and_matching(reader, header):
            summary["kept"] += 1
            seen += len(reader)
            continue
        writer = _PartialWriter(reader.path, header)
        seen += writer.done
        try:
            for start in range(writer.done, len(reader), info.batch_size):
                stop = min(start + info.batch_size, len(reader))
                crops = np.stack([reader.query_rgb(i) for i in range(start, stop)])
                writer.append(np.asarray(encode(crops), np.float32))
                seen += stop - start
                summary["records_encoded"] += stop - start
                if time.perf_counter() - last_log >= log_every_s:
                    last_log = time.perf_counter()
                    _log_progress(number, len(shards), reader, writer.done, seen, total, t0)
        finally:
            writer.finish()
        summary["written"] += 1
        _log_progress(number, len(shards), reader, writer.done, seen, total, t0)
    summary["seconds"] = round(time.perf_counter() - t0, 3)
    return summary


def _complete_and_matching(reader, header: LatentHeader) -> bool:
    final = sidecar_path(reader.path)
    if not final.exists():
        return False
    old, _ = read_header(final)
    changed = old.differences(header)
    if changed:
        raise LatentSidecarError(
            f"{final}: complete sidecar with a different {changed} (vae_fingerprint "
            f"{old.vae_fingerprint} vs {header.vae_fingerprint}); refusing to overwrite it: "
            "delete it to rewrite with these weights"
        )
    return True


def _log_progress(number, count, reader, done, seen, total, t0) -> None:
    rate = seen / max(time.perf_counter() - t0, 1e-9)
    log.info(
        "latents: shard %d/%d %s %d/%d records; all shards %d/%d (%.1f records/s, ETA %.0f s)",
        number, count, reader.path.name, done, len(reader), seen, total, rate,
        (total - seen) / max(rate, 1e-9),
    )  # fmt: skip


def check_latent_weights(
    sidecars: Sequence[LatentSidecar],
    fingerprint: str,
    dtypes: dict,
    whose: str = "this run's VAE",
) -> None:
    """Raise LatentSidecarError naming the first sidecar whose VAE fingerprint or encoder
    dtypes differ from `whose` (`fingerprint`, `dtypes`: the run's, or another sidecar's), and
    the command that rewrites it."""
    for sidecar in sidecars:
        header = sidecar.header
        if header.vae_fingerprint != fingerprint or header.encoder != dict(dtypes):
            raise LatentSidecarError(
                f"{sidecar.path}: query latents written with VAE {header.vae_fingerprint} "
                f"({header.encoder}), {whose} is {fingerprint} ({dict(dtypes)}); delete the "
                f"sidecars and rerun `{LATENTS_COMMAND}` with this run's --init-from weights"
            )
