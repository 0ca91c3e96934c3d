"""`DataConfig`: which pair source to read and how pair records are built, shuffled, augmented.

Frozen dataclasses (o2a_jax.config conventions): `validate()` runs on construction and raises
ConfigError naming the key. Lengths in metres, image sizes in pixels.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from typing import Literal

from o2a_jax.config import ConfigError, FieldCheck, check_fields
from o2a_jax.data.reader_registry import source_names
from o2a_jax.data.record import QUERY_INPUTS
from o2a_jax.data.record_settings import RecordSettings
from o2a_jax.data.synthetic.config import SyntheticConfig, check_symmetry_capacity

REFERENCE_POOLS = ("filtered", "all_views")
"""`random_in_scene` reference pools (o2a_jax.data.readers.bop)."""


@dataclass(frozen=True)
class AugmentConfig:
    """Training augmentation (o2a_jax.data.augment), deterministic given (seed, epoch, index).

    Colour jitter factors are drawn uniformly in [1 - x, 1 + x] per view (brightness, contrast,
    saturation). The reference mask is eroded or dilated by 1..`ref_mask_noise_px` pixels with
    probability `ref_mask_noise_prob` (simulated segmentation error on the network's condition
    input). Reference depth noise: Gaussian std in metres along the viewing ray, reference ROC
    recomputed with the unchanged scale S. Crop jitter: with probability `crop_jitter_prob` each
    crop is re-cut around a centre shifted by up to `crop_shift` of the side and a side scaled by
    up to 1 +- `crop_scale`.
    """

    enabled: bool = False
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    ref_mask_noise_prob: float = 0.0
    ref_mask_noise_px: int = 2
    ref_depth_noise_std: float = 0.0
    crop_jitter_prob: float = 0.0
    crop_shift: float = 0.05
    crop_scale: float = 0.1

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ConfigError naming the first invalid field."""
        check_fields(
            self,
            [
                ("brightness", 0.0 <= self.brightness < 1.0, "in [0, 1)"),
                ("contrast", 0.0 <= self.contrast < 1.0, "in [0, 1)"),
                ("saturation", 0.0 <= self.saturation < 1.0, "in [0, 1)"),
                ("ref_mask_noise_prob", 0.0 <= self.ref_mask_noise_prob <= 1.0, "in [0, 1]"),
                ("ref_mask_noise_px", self.ref_mask_noise_px >= 1, ">= 1"),
                ("ref_depth_noise_std", self.ref_depth_noise_std >= 0.0, ">= 0"),
                ("crop_jitter_prob", 0.0 <= self.crop_jitter_prob <= 1.0, "in [0, 1]"),
                ("crop_shift", 0.0 <= self.crop_shift <= 0.5, "in [0, 0.5]"),
                ("crop_scale", 0.0 <= self.crop_scale < 1.0, "in [0, 1)"),
            ],
        )


@dataclass(frozen=True)
class SourceSelection:
    """Which pairs a source reads (the reader and its dataset selection); the record settings
    are DataConfig's. Fields: see DataConfig."""

    source: str = "synthetic"
    root: str = ""
    split: str = "train"
    pairing: Literal["first_view", "random_in_scene", "pair_list"] = "first_view"
    pair_list: str = ""
    models_dir: str = "models_eval"
    obj_ids: tuple[int, ...] = ()
    max_pairs: int = 0
    single_object_only: bool = False
    min_bbox_visib: int = 0
    reference_pool: Literal["filtered", "all_views"] = "filtered"
    models_info: str = ""


def _selection_checks(sel: SourceSelection) -> list[FieldCheck]:
    """The checks of the BOP-only selection keys, for a config or a member."""
    pool_ok = sel.reference_pool == "filtered" or (
        sel.source == "bop" and sel.pairing == "random_in_scene"
    )
    info = sel.models_info
    info_ok = not info or (
        sel.source == "bop" and info.endswith(".json") and not os.path.isabs(info)
    )
    return [
        ("reference_pool", sel.reference_pool in REFERENCE_POOLS, f"one of {REFERENCE_POOLS}"),
        ("reference_pool", pool_ok, "'filtered' unless source 'bop' with 'random_in_scene'"),
        ("models_info", info_ok, "'' or a .json path relative to a 'bop' source's root"),
    ]


@dataclass(frozen=True)
class SourceConfig(SourceSelection):
    """One member of a combined training source (`DataConfig.sources`): a `SourceSelection`
    and a `name` for the log (default "SOURCE:ROOT-FOLDER"). The record settings (crop, ROC
    rule, symmetries, pixel minimums) are the enclosing DataConfig's, shared by every member.
    The official OO3D-9D training filters are `single_object_only=true, min_bbox_visib=50`
    with `pairing="random_in_scene"`, `reference_pool="all_views"` and
    `models_info="models_info_with_symmetry.json"` (configs/sd15_official.py).
    """

    name: str = ""

    @property
    def label(self) -> str:
        folder = self.root.rstrip("/").split("/")[-1]
        return self.name or ":".join(p for p in (self.source, folder) if p)


def _check_members(key: str, members: tuple[SourceConfig, ...]) -> None:
    """ConfigError naming `DataConfig.<key>[i]`'s first invalid field, or repeated names."""
    for i, member in enumerate(members):
        where = f"DataConfig.{key}[{i}]"
        if member.source not in source_names():
            raise ConfigError(f"{where}.source: {member.source!r} is not one of {source_names()}")
        if member.source != "synthetic" and not member.root:
            raise ConfigError(f"{where}.root: a dataset / shard folder for {member.source!r}")
        check_fields(member, _selection_checks(member), owner=where)
    labels = [m.label for m in members]
    if len(set(labels)) != len(labels):
        raise ConfigError(f"DataConfig.{key}: member names {labels} repeat; set 'name'")


@dataclass(frozen=True)
class DataConfig(SourceSelection, RecordSettings):
    """Pair source and pair-record settings (the fields of `RecordSettings`, one key each for
    every source; `record_settings()` gives them alone).

    source: "synthetic" (embedded generator, `synthetic` settings), "shards" (shard files under
      `root`, see o2a_jax.data.shards) or a reader name (o2a_jax.data.reader_registry, dataset
      under `root`).
    split: the reader's split folder ("test", "train", "real_test"...) or the synthetic split
      ("train" / "heldout").
    crop_*, roc_rule, max_symmetries, max_sym_disc_step, min_*_pixels, depth_outlier_filter:
      the `RecordSettings` of o2a_jax.data.pairs.make_pair_record (docs/evaluation.md §8).
    pairing: BOP reader reference rule: "first_view" (LM / YCB-V: first image per (scene,
      object) is the reference, every view a query), "random_in_scene" (OO3D-9D: a reference
      drawn per query from the same scene folder, fixed by `seed`), "pair_list" (Oryon
      `instance_list.txt` at `pair_list`).
    models_dir: BOP model folder used for model points ("models_eval" or "models").
    single_object_only, min_bbox_visib: BOP reader query filters (frames showing one object;
      a visible bbox side of at least this many pixels), the official OO3D-9D training rules.
    reference_pool: where "random_in_scene" draws a query's reference from: "filtered" (the
      instances of the object in the scene folder that pass the query filters) or
      "all_views" (every view of the scene folder annotating the object, before the query
      filters: the official OO3D-9D rule).
    models_info: BOP reader: the models_info JSON (diameters, symmetries), relative to `root`
      (official OO3D-9D: "models_info_with_symmetry.json"); "" = `<models_dir>/models_info.json`,
      else `models_info_with_symmetry.json`, else `models_info.json` in `root`.
    sources: a combined source (the official training set: OO3D-9D + GSO + Objaverse): the
      members (`SourceConfig`) are opened with this config's record settings, concatenated
      in order and shuffled together by the loader; `source` / `split` / ... here are then
      unused, and `root` (when set) is the folder a member's relative root is read under.
      Per-member pair counts are logged at start.
    validation: held-out pairs for the training loop's validation loss (empty = none):
      members as in `sources` (relative roots under `root`, this config's record settings,
      `max_pairs` caps a member), read in order, unshuffled and unaugmented
      (`validation_data`).
    obj_ids: restrict to these object ids (empty = all). max_pairs: use only the first
      `max_pairs` pairs (0 = all).
    seed, shuffle, prefetch: loader settings (prefetch = batches queued by the background
      thread, or by each worker process).
    workers, worker_processes: decode threads of the in-process loader, or (worker_processes
      > 0, workers then 1) that many worker processes (o2a_jax.data.worker_loader); the
      batches are the same either way.
    query_input: "rgb" (the query crop; the step runs the VAE) or "latents" (the query's VAE
      latent from the shards' sidecars, `o2a-shards latents`; shard sources only, no
      augmentation, which would change the RGB the latents were computed from).
    """

    sources: tuple[SourceConfig, ...] = ()
    validation: tuple[SourceConfig, ...] = ()
    seed: int = 0
    shuffle: bool = True
    prefetch: int = 2
    workers: int = 1
    worker_processes: int = 0
    query_input: Literal["rgb", "latents"] = "rgb"
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ConfigError naming the first invalid field."""
        RecordSettings.validate(self)
        check_fields(
            self,
            [
                ("source", self.source in source_names(), f"one of {source_names()}"),
                (
                    "root",
                    self.source == "synthetic" or bool(self.root) or bool(self.sources),
                    f"a dataset / shard folder for source {self.source!r}",
                ),
                ("min_bbox_visib", self.min_bbox_visib >= 0, ">= 0 px"),
                ("split", bool(self.split), "a non-empty split name"),
                (
                    "pair_list",
                    self.pairing != "pair_list" or bool(self.pair_list),
                    "a path when pairing = 'pair_list'",
                ),
                ("obj_ids", all(i >= 0 for i in self.obj_ids), "non-negative ids"),
                ("max_pairs", self.max_pairs >= 0, ">= 0 (0 = all)"),
                ("prefetch", self.prefetch >= 0, ">= 0"),
                (
                    "symmetry_overflow",
                    self.symmetry_overflow == "skip",
                    "'skip' (training's loss needs every symmetry transform; 'identity' is "
                    "evaluation's rule, set by its sources)",
                ),
                ("workers", self.workers >= 1, ">= 1"),
                ("worker_processes", self.worker_processes >= 0, ">= 0 (0 = in-process threads)"),
                (
                    "workers",
                    self.worker_processes == 0 or self.workers == 1,
                    "1 when worker_processes > 0 (each worker process decodes with one thread)",
                ),
                ("query_input", self.query_input in QUERY_INPUTS, f"one of {QUERY_INPUTS}"),
                *_selection_checks(self),
            ],
        )
        if self.query_input == "latents":
            kinds = {m.source for m in self.sources} or {self.source}
            kinds |= {m.source for m in self.validation}
            if kinds != {"shards"} or self.augment.enabled:
                raise ConfigError(
                    f"DataConfig.query_input: 'latents' needs shard sources (got {sorted(kinds)})"
                    f" and augment.enabled false (got {self.augment.enabled}): latents are "
                    "stored per shard record and augmentation would change the query RGB"
                )
        _check_members("sources", self.sources)
        _check_members("validation", self.validation)
        if "synthetic" in (self.source, *(m.source for m in (*self.sources, *self.validation))):
            check_symmetry_capacity(self.synthetic, self)

    def validation_data(self) -> DataConfig:
        """The config of the validation pairs: `validation` as the members, no shuffle, no
        augmentation (ConfigError when `validation` is empty)."""
        if not self.validation:
            raise ConfigError("DataConfig.validation: no validation members")
        return dataclasses.replace(
            self,
            sources=self.validation,
            validation=(),
            shuffle=False,
            augment=dataclasses.replace(self.augment, enabled=False),
        )

    def member(self, index: int) -> DataConfig:
        """This config with `sources[index]`'s selection in place of its own (no members), the
        member's root read under this config's `root` when that is set (an absolute member
        root stays as it is)."""
        chosen = self.sources[index]
        fields = {f.name: getattr(chosen, f.name) for f in dataclasses.fields(SourceSelection)}
        if self.root and chosen.root:
            fields["root"] = os.path.join(self.root, chosen.root)
        return dataclasses.replace(self, sources=(), **fields)
