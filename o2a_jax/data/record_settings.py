"""`RecordSettings`: how a pair record is cut from two views, in one type.

`make_pair_record` (o2a_jax.data.pairs) reads these ten settings; training takes them from the
data config (`DataConfig` derives from this class, so each is one `data.*` key for every
source), evaluation from its protocol (`EvalProtocol.record_settings`), the inference API from its
arguments. Nothing else spells them out.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

from o2a_jax.config import check_fields
from o2a_jax.data.crop import CROP_MODES
from o2a_jax.data.record import MAX_SYMMETRIES
from o2a_jax.geometry.roc import ROC_RULES

SYMMETRY_OVERFLOW_RULES = ("skip", "identity")


@dataclass(frozen=True)
class RecordSettings:
    """The pair-record settings (validated on construction; errors name the field).

    crop_size: output crop side, px. crop_ratio: box enlargement r (1.2 training, 1.5 the
    official test loaders). crop_mode: "train" (clipped window resized) or "test" (zero-padded
    square canvas). roc_rule: "drop" (training) or "clip" (test) for query ROC outside [0, 1].
    max_symmetries, max_sym_disc_step: symmetry padding and discretisation (evaluation.md §5).
    min_ref_pixels, min_query_pixels: minimum object pixels with valid depth (full resolution,
    after filtering and the ROC rule) below which the pair is skipped. depth_outlier_filter:
    keep |z - mean z| <= this many metres, None = off (official LM / YCB-V: 0.1).
    symmetry_overflow: an object whose symmetry set exceeds `max_symmetries` is "skip"ped (a
    counted `symmetries_over_padding` skip: training, whose loss needs every transform) or its
    record holds the "identity" alone (evaluation: the metrics take the object's whole set).
    Only evaluation sets "identity" (`ViewEvalSource`, `SyntheticEvalSource`); `DataConfig`
    refuses it, so a training run never learns from an identity-only symmetry set.
    """

    crop_size: int = 192
    crop_ratio: float = 1.2
    crop_mode: Literal["train", "test"] = "train"
    roc_rule: Literal["drop", "clip"] = "drop"
    max_symmetries: int = MAX_SYMMETRIES
    max_sym_disc_step: float = 0.05
    min_ref_pixels: int = 1
    min_query_pixels: int = 50
    depth_outlier_filter: float | None = None
    symmetry_overflow: Literal["skip", "identity"] = "skip"

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ConfigError naming the first invalid setting (as `<Class>.<field>`)."""
        outlier = self.depth_outlier_filter
        checks = [
            ("crop_size", self.crop_size >= 8, ">= 8"),
            ("crop_ratio", self.crop_ratio >= 1.0, ">= 1"),
            ("crop_mode", self.crop_mode in CROP_MODES, f"one of {CROP_MODES}"),
            ("roc_rule", self.roc_rule in ROC_RULES, f"one of {ROC_RULES}"),
            ("max_symmetries", self.max_symmetries >= 1, ">= 1"),
            ("max_sym_disc_step", 0.0 < self.max_sym_disc_step <= 1.0, "in (0, 1]"),
            ("min_ref_pixels", self.min_ref_pixels >= 1, ">= 1"),
            ("min_query_pixels", self.min_query_pixels >= 1, ">= 1"),
            ("depth_outlier_filter", outlier is None or outlier > 0, "None or > 0 m"),
            (
                "symmetry_overflow",
                self.symmetry_overflow in SYMMETRY_OVERFLOW_RULES,
                f"one of {SYMMETRY_OVERFLOW_RULES}",
            ),
        ]
        check_fields(self, checks)

    def record_settings(self) -> RecordSettings:
        """These settings alone (a plain RecordSettings, also from a subclass such as
        DataConfig)."""
        return RecordSettings(
            **{f.name: getattr(self, f.name) for f in dataclasses.fields(RecordSettings)}
        )


RECORD_SETTING_NAMES = tuple(f.name for f in dataclasses.fields(RecordSettings))
