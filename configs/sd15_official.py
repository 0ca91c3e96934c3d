"""configs/sd15 (model, length, batch, optimiser, schedule, loss) on the official training mix.

The official `train.py` reads one data folder holding `ov9d/`, `gso/` and `objaverse/`
(`dataset/combined_dataset.py`, data_type "train"); `data.root` is that folder here and each
member's root is read under it:
- OO3D-9D train (`ov9d/train/<category>_<idx>_<k>/`, BOP scene-wise): frames with one annotated
  object whose visible bbox is at least 50 x 50 px are the queries; each query's reference is
  drawn from every view of its scene folder, unfiltered (`reference_pool="all_views"`, fixed by
  `data.seed`); symmetries and diameters from `ov9d/models_info_with_symmetry.json` only.
- GSO and Objaverse (FoundationPose Isaac-Replicator renders, `gso/` and `objaverse/`): one
  member reading both sets, one pair per (frame, object), the occlusion filter at 0.5.
- validation loss at each epoch end (`data.validation`, o2a_jax.train.validation), as the
  official `validate()`: the OO3D-9D test split (`ov9d/test/<category>/<scene>/`, which the
  official `train.sh` moves into `test/all/`: the same scenes) with the training filters,
  pairing and symmetry file, the model in evaluation mode. Nothing more to set than
  `data.root`; `--set data.validation=[]` turns it off, a member's `max_pairs` caps it.
What still differs from the official data (sizes, and where they are not measured):
docs/official_recipe.md.

COMMAND: python train.py --config configs/sd15_official --init-from <converted SD-1.5 dir> \
  --set data.root=<folder holding ov9d/, gso/, objaverse/> --workdir <run dir>
"""

import dataclasses

from configs.sd15 import get_config as sd15_config
from o2a_jax.data.config import SourceConfig
from o2a_jax.experiment import ExperimentConfig

DATA_ROOT = "<folder holding ov9d/, gso/, objaverse/>"
"""Placeholder for `data.root`: opening the members names it until it is set."""

OFFICIAL_SOURCES = (
    SourceConfig(
        source="bop",
        root="ov9d",
        split="train",
        pairing="random_in_scene",
        single_object_only=True,
        min_bbox_visib=50,
        reference_pool="all_views",
        models_info="models_info_with_symmetry.json",
        name="oo3d-9d",
    ),
    SourceConfig(source="foundationpose", root=".", name="gso+objaverse"),
)

VALIDATION = (
    dataclasses.replace(OFFICIAL_SOURCES[0], split="test", name="oo3d-9d-test"),
)  # the official data_val "test" (combined_dataset reads only ov9d for it)


def get_config() -> ExperimentConfig:
    cfg = sd15_config()
    data = dataclasses.replace(
        cfg.data, root=DATA_ROOT, sources=OFFICIAL_SOURCES, validation=VALIDATION
    )
    return dataclasses.replace(cfg, data=data)
