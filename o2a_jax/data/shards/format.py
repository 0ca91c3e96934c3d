"""The shard file format: layout, per-field codecs, record encoding and decoding.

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
(OO3D-9D, GSO, Objaverse) live in one folder and read as one set.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np

from ..record import PAIR_FIELDS, unit_rgb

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


def field_codecs(rgb_codec: str) -> dict[str, str]:
    """The codec of every `PAIR_FIELDS` entry of a shard whose RGB crops use `rgb_codec`."""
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


def decode_masked_f32z(data: bytes | memoryview, count: int) -> np.ndarray:
    """(count,) float32 of a `masked_f32z` payload: inflate into a buffer of the known size (no
    regrowth), then join the 4 byte planes with shifts on contiguous uint32 rows (a uint8
    transpose is ~5x slower)."""
    raw = zlib.decompress(data, bufsize=max(1, 4 * count))
    if len(raw) != 4 * count:
        raise ShardFormatError(
            f"masked_f32z payload: {len(raw)} bytes for {count} values (expected {4 * count})"
        )
    planes = np.frombuffer(raw, np.uint8).reshape(4, count)
    word = planes[3].astype("<u4")
    for plane in (planes[2], planes[1], planes[0]):
        word <<= 8
        word |= plane
    return word.view("<f4")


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
    buf: memoryview | bytes,
    codecs: dict[str, str],
    crop_size: int,
    max_symmetries: int,
    *,
    skip: frozenset[str] = frozenset(),
) -> dict[str, np.ndarray]:
    """Inverse of `encode_record` (masks decoded before the maps that depend on them); the
    fields in `skip` are not decoded and are absent from the result (a mask can be skipped
    only with the maps stored under it, e.g. `skip={"query_rgb"}` for latent records)."""
    sizes = {"H": crop_size, "W": crop_size, "S": max_symmetries}
    payloads, pos = {}, 0
    for name in PAIR_FIELDS:
        (length,) = struct.unpack_from("<I", buf, pos)
        payloads[name] = buf[pos + 4 : pos + 4 + length]
        pos += 4 + length
    out: dict[str, np.ndarray] = {}
    pixels: dict[str, np.ndarray] = {}  # flat indices of each mask, shared by its maps
    for name, spec in sorted(PAIR_FIELDS.items(), key=lambda kv: kv[0] in _MASK_OF):
        if name in skip:
            continue
        shape = tuple(sizes[d] if isinstance(d, str) else d for d in spec.shape)
        codec, data = codecs[name], payloads[name]
        if codec in RGB_CODECS:
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            # channel swap in OpenCV: ~5x faster than casting the reversed-stride img[..., ::-1]
            out[name] = unit_rgb(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        elif codec == "packbits":
            bits = np.unpackbits(np.frombuffer(data, np.uint8), count=int(np.prod(shape)))
            out[name] = bits.astype(bool).reshape(shape)
        elif codec == "masked_f32z":
            mask_name = _MASK_OF[name]
            if mask_name not in pixels:
                pixels[mask_name] = np.flatnonzero(out[mask_name])
            values = decode_masked_f32z(data, 3 * len(pixels[mask_name])).reshape(-1, 3)
            full = np.zeros((shape[0] * shape[1], 3), np.float32)
            full.view("V12")[pixels[mask_name], 0] = values.view("V12")[:, 0]  # whole rows
            out[name] = full.reshape(shape)
        else:
            raw = zlib.decompress(data) if codec == "zraw" else data
            out[name] = np.frombuffer(raw, spec.dtype.newbyteorder("<")).reshape(shape).copy()
    return {name: out[name] for name in PAIR_FIELDS if name not in skip}
