"""Shard files of pair records: an indexed, memory-mapped, random-access container.

File layout (all integers little-endian), format version `FORMAT_VERSION`:

    b"O2APAIRS" | uint32 version | uint32 n | header JSON (n bytes, utf-8)
    record 0 | record 1 | ... | record N-1
    uint64 offsets[N + 1] (absolute byte offsets of the records) | uint64 N | b"O2AINDEX"

The header JSON holds the format version, crop size, max symmetries and the codec of every
field; the index sits at the end so a shard is written in one streaming pass. A record is, for
each field of `record.PAIR_FIELDS` in order, `uint32 length | payload`:

* RGB crops: PNG of `round(255 x)` (lossless: the pair builder makes x = uint8 / 255, so the
  round trip is exact), or JPEG (`rgb_codec="jpeg"`, lossy, smaller);
* masks: `np.packbits` (lossless);
* point and ROC maps: the float32 values at the pixels of their view's mask only (the record
  contract makes them 0 elsewhere; the writer checks it), byte-shuffled (4 byte planes) and
  zlib-compressed (level 1): float32 is stored exactly, the size scales with the object, not the
  crop, and shrinks ~2.7x (benchmarks/bench_data_shards.py);
* everything else: raw bytes of the field's dtype (`sym_transforms` zlib-compressed: its identity
  padding compresses ~20x).

Reading a shard of another format version raises `ShardFormatError` naming the path and both
versions. File names carry a source prefix (`shard_name`), so shards of several sources
(OO3D-9D, GSO, Objaverse) live in one folder and read as one set; `ShardedPairSource.counts`
gives the records per prefix.
CLI (`o2a_jax.data.shards_cli`): `python -m o2a_jax.data.shards_cli write --source NAME --out DIR
--num-shards N ...` (or `o2a-shards write ...`).
"""

from __future__ import annotations

import json
import logging
import mmap
import struct
import time
import zlib
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from .record import PAIR_FIELDS, validate_pair_record
from .skips import SampleSkipped, SkipCounter

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
MAGIC = b"O2APAIRS"
INDEX_MAGIC = b"O2AINDEX"
SUFFIX = ".o2ashard"
RGB_CODECS = ("png", "jpeg")
_MASK_OF = {
    "ref_points": "ref_mask",
    "ref_roc": "ref_mask",
    "query_points": "query_mask",
    "query_roc": "query_mask",
}


class ShardFormatError(ValueError):
    """A file is not a pair shard, is truncated, or has an incompatible format / shape."""


def shard_name(index: int, count: int, prefix: str = "pairs") -> str:
    """File name of shard `index` of `count`; `prefix` names the source, so shards of several
    sources can share one folder."""
    return f"{prefix}-{index:05d}-of-{count:05d}{SUFFIX}"


def shard_prefix(path: str | Path) -> str:
    """The source prefix of a shard file name written by `write_shards`."""
    name = Path(path).name
    parts = name[: -len(SUFFIX)].rsplit("-", 3) if name.endswith(SUFFIX) else [name]
    return parts[0] if len(parts) == 4 and parts[2] == "of" else name


def _codecs(rgb_codec: str) -> dict[str, str]:
    out = {}
    for name, spec in PAIR_FIELDS.items():
        if name.endswith("_rgb"):
            out[name] = rgb_codec
        elif spec.dtype == np.dtype(bool) and len(spec.shape) == 2:
            out[name] = "packbits"
        elif name in _MASK_OF:
            out[name] = "masked_f32z"
        elif name == "sym_transforms":
            out[name] = "zraw"
        else:
            out[name] = "raw"
    return out


def _encode_field(name, value, codec, record, jpeg_quality) -> bytes:
    if codec in RGB_CODECS:
        img = np.clip(np.rint(value * 255.0), 0, 255).astype(np.uint8)[:, :, ::-1]
        ext, params = (".png", [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if codec == "jpeg":
            ext, params = ".jpg", [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality]
        ok, buf = cv2.imencode(ext, img, params)
        if not ok:
            raise ValueError(f"record field '{name}': {codec} encoding failed")
        return buf.tobytes()
    if codec == "packbits":
        return np.packbits(value.reshape(-1)).tobytes()
    if codec == "masked_f32z":
        mask = record[_MASK_OF[name]]
        if np.any(value[~mask]):
            raise ValueError(f"record field '{name}': nonzero values outside {_MASK_OF[name]}")
        planes = np.ascontiguousarray(value[mask], dtype="<f4").view(np.uint8).reshape(-1, 4)
        return zlib.compress(np.ascontiguousarray(planes.T).tobytes(), 1)
    raw = np.ascontiguousarray(value, dtype=PAIR_FIELDS[name].dtype.newbyteorder("<")).tobytes()
    return zlib.compress(raw, 1) if codec == "zraw" else raw


def encode_record(
    record: dict[str, np.ndarray], codecs: dict[str, str], jpeg_quality: int = 95
) -> bytes:
    """Bytes of one pair record (layout in the module doc)."""
    parts = []
    for name in PAIR_FIELDS:
        payload = _encode_field(name, np.asarray(record[name]), codecs[name], record, jpeg_quality)
        parts.append(struct.pack("<I", len(payload)))
        parts.append(payload)
    return b"".join(parts)


def decode_record(
    buf: memoryview | bytes, codecs: dict[str, str], crop_size: int, max_symmetries: int
) -> dict[str, np.ndarray]:
    """Inverse of `encode_record` (masks decoded before the maps that depend on them)."""
    sizes = {"H": crop_size, "W": crop_size, "S": max_symmetries}
    payloads, pos = {}, 0
    for name in PAIR_FIELDS:
        (length,) = struct.unpack_from("<I", buf, pos)
        payloads[name] = buf[pos + 4 : pos + 4 + length]
        pos += 4 + length
    out: dict[str, np.ndarray] = {}
    pixels: dict[str, np.ndarray] = {}  # flat indices of each mask, shared by its maps
    for name, spec in sorted(PAIR_FIELDS.items(), key=lambda kv: kv[0] in _MASK_OF):
        shape = tuple(sizes[d] if isinstance(d, str) else d for d in spec.shape)
        codec, data = codecs[name], payloads[name]
        if codec in RGB_CODECS:
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            out[name] = img[:, :, ::-1].astype(np.float32) / np.float32(255)
        elif codec == "packbits":
            bits = np.unpackbits(np.frombuffer(data, np.uint8), count=int(np.prod(shape)))
            out[name] = bits.astype(bool).reshape(shape)
        elif codec == "masked_f32z":
            mask_name = _MASK_OF[name]
            if mask_name not in pixels:
                pixels[mask_name] = np.flatnonzero(out[mask_name])
            planes = np.frombuffer(zlib.decompress(data), np.uint8).reshape(4, -1)
            values = np.ascontiguousarray(planes.T).view("<f4").reshape(-1, 3)
            full = np.zeros((shape[0] * shape[1], 3), np.float32)
            full[pixels[mask_name]] = values
            out[name] = full.reshape(shape)
        else:
            raw = zlib.decompress(data) if codec == "zraw" else data
            out[name] = np.frombuffer(raw, spec.dtype.newbyteorder("<")).reshape(shape).copy()
    return {name: out[name] for name in PAIR_FIELDS}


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
        self.codecs = _codecs(rgb_codec)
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
