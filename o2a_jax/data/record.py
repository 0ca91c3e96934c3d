"""The pair record: the one host-side format every data source produces and every consumer reads.

A *pair record* is a flat `dict[str, np.ndarray]` describing one reference-query pair of the same
object. A *batch* is the same dict with a leading batch axis on every field. All sources
(synthetic generator, BOP / FoundationPose / Real275 readers, shard files) produce exactly these
fields; the training step and the evaluation code consume nothing else.

Frames and units: point maps are in metres in the camera frame of their own view; poses are 4x4
float32, metres; absolute poses map object (model) coordinates to camera coordinates; `rel_pose`
maps reference-camera coordinates to query-camera coordinates (T_rel = T_q inv(T_ref)). Crops are
`crop_size` x `crop_size` (192 by default), NHWC.

Under `data.query_input = "latents"` (shard sources with latent sidecars,
o2a_jax.data.shards.latents) a record has `QUERY_LATENT` in place of `query_rgb`: the query
crop's VAE latent, (H/8, W/8, C) float32, as the model's `encode_query` gives it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from o2a_jax.models.inputs import QUERY_LATENT


@dataclass(frozen=True)
class FieldSpec:
    """Shape template (symbols: H, W = crop size, S = max symmetries) and dtype of one field."""

    shape: tuple[str | int, ...]
    dtype: np.dtype
    doc: str


_F32 = np.dtype(np.float32)

QUERY_INPUTS = ("rgb", "latents")
"""The values of `data.query_input`: records with `query_rgb`, or with `QUERY_LATENT` in its
place (module doc)."""

MAX_SYMMETRIES = 128
"""Default length of the padded symmetry axis S: every object's set fits at step 0.05 up to one
discrete and one continuous symmetry (2 x 63 = 126, T-LESS objects 1-4)."""

PAIR_FIELDS: dict[str, FieldSpec] = {
    "ref_rgb": FieldSpec(("H", "W", 3), _F32, "reference RGB crop in [0, 1]"),
    "ref_mask": FieldSpec(("H", "W"), np.dtype(bool), "reference object pixels with valid depth"),
    "ref_points": FieldSpec(("H", "W", 3), _F32, "reference point map, m, ref camera; 0 off-mask"),
    "ref_roc": FieldSpec(("H", "W", 3), _F32, "reference ROC map S·P + 0.5 in [0,1]; 0 off-mask"),
    "ref_K": FieldSpec((3, 3), _F32, "reference crop intrinsics, px"),
    "ref_K_full": FieldSpec((3, 3), _F32, "reference full-image intrinsics, px"),
    "ref_pose": FieldSpec((4, 4), _F32, "GT object-to-reference-camera pose, m"),
    "query_rgb": FieldSpec(("H", "W", 3), _F32, "query RGB crop in [0, 1] (background kept)"),
    "query_mask": FieldSpec(("H", "W"), np.dtype(bool), "query object pixels used by loss/solver"),
    "query_points": FieldSpec(("H", "W", 3), _F32, "query point map, m, query camera; 0 off-mask"),
    "query_roc": FieldSpec(("H", "W", 3), _F32, "query GT ROC S·inv(T_rel)·P_Q + 0.5; 0 off-mask"),
    "query_K": FieldSpec((3, 3), _F32, "query crop intrinsics, px"),
    "query_K_full": FieldSpec((3, 3), _F32, "query full-image intrinsics, px"),
    "query_pose": FieldSpec((4, 4), _F32, "GT object-to-query-camera pose, m"),
    "roc_scale": FieldSpec((4, 4), _F32, "ROC scale matrix S (reference camera frame -> ROC-0.5)"),
    "rel_pose": FieldSpec((4, 4), _F32, "GT relative pose T_q inv(T_ref), ref cam -> query cam"),
    "sym_transforms": FieldSpec(("S", 4, 4), _F32, "model-frame symmetries, m, identity first"),
    "sym_count": FieldSpec((), np.dtype(np.int32), "number of valid entries in sym_transforms"),
    "obj_id": FieldSpec((), np.dtype(np.int32), "object id within its dataset"),
    "diameter": FieldSpec((), _F32, "object diameter, m (0 when unknown)"),
}


def unit_rgb(rgb: np.ndarray) -> np.ndarray:
    """uint8 RGB (..., 3) -> float32 in [0, 1] (`float32(v) / 255`): the one conversion of the
    record's RGB crops, so the pair builder and the shard decoder give bit-identical values."""
    out = rgb.astype(np.float32)
    out /= np.float32(255)
    return out


def field_shape(spec: FieldSpec, crop_size: int, max_symmetries: int) -> tuple[int, ...]:
    """The concrete shape of one field of a pair record (no batch axis)."""
    sizes = {"H": crop_size, "W": crop_size, "S": max_symmetries}
    return tuple(sizes[d] if isinstance(d, str) else d for d in spec.shape)


def validate_pair_record(
    record: dict[str, np.ndarray], *, crop_size: int, max_symmetries: int, batched: bool = False
) -> None:
    """Raise ValueError naming the first missing, extra, mis-shaped or mis-typed field."""
    missing = sorted(set(PAIR_FIELDS) - set(record))
    extra = sorted(set(record) - set(PAIR_FIELDS))
    if missing or extra:
        raise ValueError(f"pair record: missing fields {missing}, unexpected fields {extra}")
    lead: tuple[int, ...] | None = None
    for name, spec in PAIR_FIELDS.items():
        value = np.asarray(record[name])
        want = field_shape(spec, crop_size, max_symmetries)
        shape = value.shape
        if batched:
            if lead is None:
                lead = shape[:1]
            if shape[:1] != lead:
                raise ValueError(f"pair batch field '{name}': batch dim {shape[:1]} != {lead}")
            shape = shape[1:]
        if shape != want:
            raise ValueError(f"pair record field '{name}': shape {shape}, expected {want}")
        if value.dtype != spec.dtype:
            raise ValueError(
                f"pair record field '{name}': dtype {value.dtype}, expected {spec.dtype}"
            )


def record_fields(record: dict[str, np.ndarray]) -> list[str]:
    """The fields a batch of records like `record` holds: `PAIR_FIELDS` in order, with
    `query_rgb` replaced by `QUERY_LATENT` when the record is a latent record."""
    if QUERY_LATENT not in record:
        return list(PAIR_FIELDS)
    return [QUERY_LATENT if n == "query_rgb" else n for n in PAIR_FIELDS]


def stack_records(records: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stack pair records into a batch (leading axis), fields as `record_fields`; every record
    must be of the same kind (ValueError naming the field one lacks)."""
    if not records:
        raise ValueError("stack_records: empty list of pair records")
    names = record_fields(records[0])
    for i, record in enumerate(records):
        missing = [n for n in names if n not in record]
        if missing:
            raise ValueError(
                f"stack_records: record {i} lacks {missing} that record 0 has (RGB and latent "
                "records cannot share a batch)"
            )
    return {name: np.stack([r[name] for r in records]) for name in names}
