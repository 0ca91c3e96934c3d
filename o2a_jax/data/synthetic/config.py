"""`SyntheticConfig`: every knob of the embedded synthetic reference-query pair generator.

Lengths are metres, angles degrees, image sizes pixels. The generator is a pure function of this
config, the split name and the pair index, so two sources built from equal configs produce
identical pairs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from o2a_jax.config import ConfigError, check_fields
from o2a_jax.data.record_settings import RecordSettings


@dataclass(frozen=True)
class SyntheticConfig:
    """Synthetic pair source settings (frozen; `validate()` runs on construction).

    Object split: object ids are 1..num_objects. When `heldout_ids` is non-empty it is the
    held-out set exactly; otherwise the last `round(heldout_fraction * num_objects)` ids (at least
    one) are held out. Train and held-out sets are disjoint by construction.
    """

    seed: int = 0
    num_objects: int = 300
    heldout_fraction: float = 0.25
    heldout_ids: tuple[int, ...] = ()
    # Virtual length of each split (pairs are generated on demand from the index).
    num_pairs: int = 100_000
    num_heldout_pairs: int = 1_000
    # Full-frame render (square) and pinhole camera.
    image_size: int = 256
    fov_deg: float = 50.0
    # Camera distance to the object centre, in object diameters.
    distance_min: float = 1.6
    distance_max: float = 3.0
    # Relative viewpoint change between reference and query (angle between viewing directions).
    view_angle_min_deg: float = 20.0
    view_angle_max_deg: float = 150.0
    # In-plane rotation of each camera about its optical axis away from upright (object +z up
    # in the image, scenes.look_at), uniform in [-x, x]; 180 = any roll.
    inplane_max_deg: float = 45.0
    # Object size range (diameter, metres) and triangle budget per object.
    diameter_min: float = 0.05
    diameter_max: float = 0.30
    max_triangles: int = 3000
    # Clutter: a textured background plane behind the object, distractor objects, occluders.
    background: Literal["texture", "none"] = "texture"
    num_distractors: int = 2
    occluders: bool = True
    occluder_probability: float = 0.5
    # Gaussian depth noise std on valid pixels (m); 0 = exact depth.
    depth_noise_std: float = 0.0
    # Fraction of objects given a discrete or continuous symmetry.
    symmetric_fraction: float = 0.3
    # Minimum visible object pixels (full frame) a view needs; views are re-drawn until this
    # holds (and until make_pair_record accepts the pair), at most `max_view_retries` times.
    min_visible_pixels: int = 200
    max_view_retries: int = 8

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ConfigError naming the first inconsistent field."""
        checks = [
            ("num_objects", self.num_objects >= 2, "at least 2 (train and held-out)"),
            ("heldout_fraction", 0.0 < self.heldout_fraction < 1.0, "in (0, 1)"),
            ("num_pairs", self.num_pairs >= 1, ">= 1"),
            ("num_heldout_pairs", self.num_heldout_pairs >= 1, ">= 1"),
            ("image_size", self.image_size >= 32, ">= 32"),
            ("fov_deg", 5.0 <= self.fov_deg <= 120.0, "in [5, 120]"),
            ("distance_min", 0.8 <= self.distance_min <= self.distance_max, "in [0.8, max]"),
            (
                "view_angle_min_deg",
                0.0 <= self.view_angle_min_deg <= self.view_angle_max_deg,
                "in [0, view_angle_max_deg]",
            ),
            ("view_angle_max_deg", self.view_angle_max_deg <= 180.0, "<= 180"),
            ("inplane_max_deg", 0.0 <= self.inplane_max_deg <= 180.0, "in [0, 180]"),
            ("diameter_min", 0.0 < self.diameter_min <= self.diameter_max, "in (0, max]"),
            ("max_triangles", self.max_triangles >= 100, ">= 100"),
            ("num_distractors", self.num_distractors >= 0, ">= 0"),
            ("occluder_probability", 0.0 <= self.occluder_probability <= 1.0, "in [0, 1]"),
            ("depth_noise_std", self.depth_noise_std >= 0.0, ">= 0"),
            ("symmetric_fraction", 0.0 <= self.symmetric_fraction <= 1.0, "in [0, 1]"),
            ("min_visible_pixels", self.min_visible_pixels >= 1, ">= 1"),
            ("max_view_retries", self.max_view_retries >= 1, ">= 1"),
        ]
        check_fields(self, checks)
        bad = [i for i in self.heldout_ids if not 1 <= i <= self.num_objects]
        if bad:
            raise ConfigError(
                f"SyntheticConfig.heldout_ids: {bad} outside 1..num_objects={self.num_objects}"
            )
        if len(set(self.heldout_ids)) >= self.num_objects:
            raise ConfigError("SyntheticConfig.heldout_ids: leaves no training object")

    def split_ids(self, split: str) -> tuple[int, ...]:
        """Object ids (1-based, sorted) of `split` ("train" or "heldout")."""
        if split not in ("train", "heldout"):
            raise ValueError(f"split: {split!r}, expected 'train' or 'heldout'")
        if self.heldout_ids:
            held = set(self.heldout_ids)
        else:
            n_held = max(1, round(self.heldout_fraction * self.num_objects))
            n_held = min(n_held, self.num_objects - 1)
            held = set(range(self.num_objects - n_held + 1, self.num_objects + 1))
        ids = range(1, self.num_objects + 1)
        if split == "heldout":
            return tuple(i for i in ids if i in held)
        return tuple(i for i in ids if i not in held)


def check_symmetry_capacity(config: SyntheticConfig, settings: RecordSettings) -> None:
    """Raise ConfigError when the record's symmetry padding cannot hold the transforms of one
    continuous symmetry at its discretisation step and the generator makes symmetric objects."""
    n_continuous = math.ceil(math.pi / settings.max_sym_disc_step)
    if config.symmetric_fraction > 0 and n_continuous > settings.max_symmetries:
        raise ConfigError(
            f"{type(settings).__name__}.max_symmetries: {settings.max_symmetries} < "
            f"{n_continuous}, the transforms of one continuous symmetry at max_sym_disc_step "
            f"{settings.max_sym_disc_step} (or set SyntheticConfig.symmetric_fraction = 0)"
        )
