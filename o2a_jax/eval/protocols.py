"""Evaluation protocols: which pairs are scored, how they are preprocessed, which metrics count.

One frozen `EvalProtocol` per benchmark of the paper (docs/evaluation.md §7) plus the embedded
synthetic held-out set. Preprocessing settings that differ between the training loader and the
official test loaders (crop enlargement 1.2 vs 1.5, zero padding, ROC out-of-range rule, depth
outlier filter) are fields whose defaults are the
official test values; every report prints them.

`get_protocol(name)` raises ValueError listing the known names for an unknown one; a new
benchmark is one `EvalProtocol` in `PROTOCOLS` (or `register_protocol`), its dataset folder
opened by the `eval.sources.DATASET_OPENERS` entry its `layout` names.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

from ..config import check_fields
from ..data.record import MAX_SYMMETRIES
from ..data.record_settings import RecordSettings

ReferenceRule = Literal["synthetic", "first_view", "first_frame", "pair_list"]
Metric = Literal["add_01d", "auc_add", "auc_adds", "ar", "nm_cm"]

LINEMOD_OBJECTS: dict[int, str] = {
    1: "ape", 2: "benchvise", 4: "camera", 5: "can", 6: "cat", 8: "driller", 9: "duck",
    10: "eggbox", 11: "glue", 12: "holepuncher", 13: "iron", 14: "lamp", 15: "phone",
}  # fmt: skip
"""The 13 LINEMOD objects of the paper's table (bowl = 3 and cup = 7 excluded)."""

LMO_OBJECTS: dict[int, str] = {k: LINEMOD_OBJECTS[k] for k in (1, 5, 6, 8, 9, 10, 11, 12)}

YCBV_OBJECTS: dict[int, str] = {
    1: "002_master_chef_can", 2: "003_cracker_box", 3: "004_sugar_box",
    4: "005_tomato_soup_can", 5: "006_mustard_bottle", 6: "007_tuna_fish_can",
    7: "008_pudding_box", 8: "009_gelatin_box", 9: "010_potted_meat_can", 10: "011_banana",
    11: "019_pitcher_base", 12: "021_bleach_cleanser", 13: "024_bowl", 14: "025_mug",
    15: "035_power_drill", 16: "036_wood_block", 17: "037_scissors", 18: "040_large_marker",
    19: "051_large_clamp", 20: "052_extra_large_clamp", 21: "061_foam_brick",
}  # fmt: skip

YCBV_GROUPS: dict[str, tuple[int, ...]] = {
    "can": (1, 4, 6, 9),
    "box": (2, 3, 7, 8),
    "bottles": (5, 11, 12),
    "blocks": (16, 21),
    "others": (10, 13, 14, 15, 17, 18, 19, 20),
}
"""Inferred YCB-V category grouping (evaluation.md §7.2: not in the paper, an assumption)."""


@dataclass(frozen=True)
class EvalProtocol:
    """Settings of one evaluation protocol.

    name: the `--dataset` value.
    title: human-readable benchmark name for reports.
    reference_rule: "synthetic" (the generator's own reference-query pairs), "first_view" (one
      reference per object: its first view in the split; LM / LM-O), "first_frame" (one
      reference per (scene, object): the first annotated frame; YCB-V), "pair_list" (the fixed
      Oryon reference-query list; Real275, TYO-L).
    tracking: the reference is encoded once per sequence and reused for every frame.
    include_reference_query: the reference image is also scored as a query (official LM/YCB-V).
    crop_ratio: crop side = crop_ratio x max(bbox w, h) (official tests 1.5; training 1.2).
    crop_mode: "test" pads the square window with zeros (official test loaders), "train"
      resizes the clipped window (training loader).
    roc_rule: query ROC values outside [0, 1]: "clip" (test loaders) or "drop" (training).
    depth_outlier_m: official LM/YCB-V filter, keep |z - mean z| <= this (m); None = off.
    metrics: what the summary reports (see `Metric`).
    objects: object id -> name for per-object tables (empty = ids as names).
    groups: category name -> object ids (YCB-V).
    paper_table: key into `paper_numbers.PAPER_TABLES`, or None when the paper has no table.
    pair_mean: the paper's mean is over its pairs (Real275, TYO-L): the table gets a "pooled"
      row (every pair at once) and the paper layout quotes it.
    vsd_mesh_dir: the BOP folder whose meshes VSD renders ("models"; T-LESS: "models_cad").
    official_vsd_mesh_dir: the folder the official evaluator renders for VSD in official mode
      (TYO-L: "models_eval"); None = `vsd_mesh_dir` in both modes.
    split: the dataset split folder the readers use.
    layout: how the dataset folder is opened: the key of `eval.sources.DATASET_OPENERS` ("bop",
      "real275"); "synthetic" is the embedded generator (no folder).
    bop_targets: a `test_targets_bop19.json` at the data root chooses the queries (BOP
      datasets scored on every target). False for the pair-list protocols (Real275, TYO-L:
      the Oryon list is the benchmark; `--targets FILE` opts in), docs/evaluation.md §7.6.
    notes: protocol facts a reader of the report should know.
    """

    name: str
    title: str
    reference_rule: ReferenceRule
    metrics: tuple[Metric, ...]
    tracking: bool = False
    include_reference_query: bool = True
    crop_ratio: float = 1.5
    crop_mode: Literal["test", "train"] = "test"
    roc_rule: Literal["clip", "drop"] = "clip"
    depth_outlier_m: float | None = None
    objects: dict[int, str] = field(default_factory=dict)
    groups: dict[str, tuple[int, ...]] = field(default_factory=dict)
    paper_table: str | None = None
    pair_mean: bool = False
    vsd_mesh_dir: str = "models"
    official_vsd_mesh_dir: str | None = None
    split: str = "test"
    layout: str = "bop"
    bop_targets: bool = True
    notes: tuple[str, ...] = ()

    def object_name(self, obj_id: int) -> str:
        """Name of `obj_id` for tables ("obj_000005" style when the protocol has no names)."""
        return self.objects.get(int(obj_id), f"obj_{int(obj_id):06d}")

    def record_settings(
        self,
        *,
        crop_size: int,
        max_symmetries: int = MAX_SYMMETRIES,
        max_sym_disc_step: float = 0.05,
    ) -> RecordSettings:
        """How this protocol cuts its records at the model's `crop_size`: its crop ratio, crop
        mode, ROC rule and depth filter; every query and reference with at least one object
        pixel with valid depth is built, as the official test loaders do (a query too small to
        solve is then scored as a failure by the runner, not dropped)."""
        return RecordSettings(
            crop_size=crop_size,
            crop_ratio=self.crop_ratio,
            crop_mode=self.crop_mode,
            roc_rule=self.roc_rule,
            max_symmetries=max_symmetries,
            max_sym_disc_step=max_sym_disc_step,
            min_ref_pixels=1,
            min_query_pixels=1,
            depth_outlier_filter=self.depth_outlier_m,
        )

    def settings(self) -> dict[str, object]:
        """The preprocessing / protocol settings printed in every report."""
        keys = (
            "reference_rule", "tracking", "include_reference_query", "crop_ratio", "crop_mode",
            "roc_rule", "depth_outlier_m", "split", "bop_targets",
        )  # fmt: skip
        return {k: getattr(self, k) for k in keys}


_OFFICIAL_LOADER_NOTE = (
    "crop ratio 1.5 with zero padding and clipped query ROC: the official LM/YCB-V test loader "
    "(training uses 1.2 without padding)"
)

PROTOCOLS: dict[str, EvalProtocol] = {
    p.name: p
    for p in (
        EvalProtocol(
            name="synthetic",
            title="Synthetic held-out objects (embedded generator)",
            reference_rule="synthetic",
            layout="synthetic",
            metrics=("add_01d", "auc_add", "auc_adds", "nm_cm", "ar"),
            include_reference_query=False,
            crop_ratio=1.2,
            crop_mode="train",
            split="heldout",
            notes=(
                "objects never seen in training; each pair = two renders of one scene",
                "crop as in training (ratio 1.2, no padding); query ROC clipped (test rule)",
                "not a paper benchmark: no paper numbers",
            ),
        ),
        EvalProtocol(
            name="linemod",
            title="LINEMOD, first view as reference (paper Table: large view variations)",
            reference_rule="first_view",
            metrics=("add_01d",),
            depth_outlier_m=0.1,
            objects=LINEMOD_OBJECTS,
            paper_table="linemod",
            notes=(_OFFICIAL_LOADER_NOTE, "BOP lm test split; record which image set is used"),
        ),
        EvalProtocol(
            name="lmo",
            title="LINEMOD-Occlusion, first occurrence as reference",
            reference_rule="first_view",
            metrics=("add_01d",),
            depth_outlier_m=0.1,
            objects=LMO_OBJECTS,
            notes=(_OFFICIAL_LOADER_NOTE, "the paper reports no LM-O table"),
        ),
        EvalProtocol(
            name="ycbv",
            title="YCB-Video, first frame as reference (paper Table: occluded YCB-Video)",
            reference_rule="first_frame",
            metrics=("auc_adds", "auc_add"),
            depth_outlier_m=0.1,
            objects=YCBV_OBJECTS,
            groups=YCBV_GROUPS,
            paper_table="ycbv",
            notes=(
                _OFFICIAL_LOADER_NOTE,
                "category grouping inferred (evaluation.md §7.2), the paper's mean row taken as "
                "the AUC pooled over all samples",
            ),
        ),
        EvalProtocol(
            name="ycbv_tracking",
            title="YCB-Video tracking, first frame held as reference (paper Table: tracking)",
            reference_rule="first_frame",
            tracking=True,
            metrics=("auc_adds", "auc_add"),
            depth_outlier_m=0.1,
            objects=YCBV_OBJECTS,
            groups=YCBV_GROUPS,
            paper_table="ycbv_tracking",
            notes=(
                _OFFICIAL_LOADER_NOTE,
                "reference encoded once per sequence; every frame estimated independently",
            ),
        ),
        EvalProtocol(
            name="tless",
            title="T-LESS (BOP test_primesense), first view as reference",
            reference_rule="first_view",
            metrics=("ar", "add_01d"),
            depth_outlier_m=0.1,
            split="test_primesense",
            vsd_mesh_dir="models_cad",
            notes=(
                "no official T-LESS loader or table: the LINEMOD rule (first view of each "
                "object per scene is the reference, also a query) and the LM/YCB-V test "
                "preprocessing are assumed",
                "BOP AR: VSD on models_cad/, MSSD / MSPD on models_eval/ with each query's own "
                "K in the default mode (the Primesense K varies per image; official mode: the "
                "reference's); objects 1-4 carry a continuous and a "
                "discrete symmetry (126 transforms at the official step 0.05)",
            ),
        ),
        EvalProtocol(
            name="real275",
            title="Real275, Oryon 2000 reference-query pairs (paper Table: Real275)",
            reference_rule="pair_list",
            metrics=("ar", "add_01d", "nm_cm"),
            include_reference_query=False,
            paper_table="real275",
            pair_mean=True,
            split="real_test",
            layout="real275",
            bop_targets=False,
            notes=(
                "GT masks (oracle); AR per pair with the query depth as test depth, VSD on the "
                "NOCS meshes (obj_models/real_test/<name>.obj); paper mean = over the pairs",
            ),
        ),
        EvalProtocol(
            name="tyol",
            title="Toyota-Light, Oryon 2000 reference-query pairs (paper Table: Toyota-Light)",
            reference_rule="pair_list",
            metrics=("ar", "add_01d"),
            include_reference_query=False,
            paper_table="tyol",
            pair_mean=True,
            official_vsd_mesh_dir="models_eval",
            bop_targets=False,
            notes=(
                "GT masks (oracle); same-scene pairs, query id >= reference id + 10; paper mean "
                "= over the pairs; VSD renders models/ (official mode: models_eval/, as the "
                "official evaluator)",
            ),
        ),
    )
}


def register_protocol(protocol: EvalProtocol) -> None:
    """Add `protocol` under its name (a `--dataset` value); a taken name is refused."""
    if protocol.name in PROTOCOLS:
        raise ValueError(f"protocol {protocol.name!r}: the name is taken")
    PROTOCOLS[protocol.name] = protocol


def known_protocols() -> tuple[str, ...]:
    """The accepted `--dataset` names."""
    return tuple(PROTOCOLS)


def get_protocol(name: str, **overrides) -> EvalProtocol:
    """The protocol called `name`, with optional field overrides (e.g. crop_ratio=1.2).

    Raises ValueError listing the known names for an unknown `name`, and naming the field for an
    unknown override or an invalid value (ConfigError, `o2a_jax.config.check_fields`).
    """
    if name not in PROTOCOLS:
        raise ValueError(f"unknown dataset {name!r}; known datasets: {', '.join(PROTOCOLS)}")
    protocol = PROTOCOLS[name]
    fields = {f.name for f in dataclasses.fields(EvalProtocol)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"protocol overrides: unknown field(s) {unknown}; known: {sorted(fields)}")
    protocol = dataclasses.replace(protocol, **overrides)
    check_fields(
        protocol,
        [
            ("crop_ratio", protocol.crop_ratio >= 1.0, ">= 1"),
            ("crop_mode", protocol.crop_mode in ("test", "train"), "'test' or 'train'"),
            ("roc_rule", protocol.roc_rule in ("clip", "drop"), "'clip' or 'drop'"),
        ],
    )
    return protocol
