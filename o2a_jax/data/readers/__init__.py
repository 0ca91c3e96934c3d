"""Dataset readers: random-access pair-record sources over datasets on disk.

Registry `READERS` maps the reader names of `DataConfig.source` to classes; `open_reader(cfg)`
builds the configured one. Every reader: `len(r)`, `r[i]` -> pair record (or SampleSkipped),
`r.model_points(obj_id)` (N, 3) metres, `r.models_info()`, `r.skips` (index-time skips).
"""

from __future__ import annotations

from ..config import READER_NAMES, DataConfig
from ._io import DatasetLayoutError
from .base import PairReader
from .bop import BopReader
from .foundationpose import FoundationPoseReader
from .real275 import Real275Reader

READERS: dict[str, type[PairReader]] = {
    "bop": BopReader,
    "foundationpose": FoundationPoseReader,
    "real275": Real275Reader,
}


def open_reader(cfg: DataConfig) -> PairReader:
    """The reader named by `cfg.source`, on `cfg.root` / `cfg.split`, with cfg's record settings."""
    common = {"pair_kwargs": cfg.pair_kwargs(), "max_pairs": cfg.max_pairs}
    if cfg.source == "bop":
        return BopReader(
            cfg.root,
            cfg.split,
            pairing=cfg.pairing,
            pair_list=cfg.pair_list or None,
            models_dir=cfg.models_dir,
            obj_ids=cfg.obj_ids,
            single_object_only=cfg.single_object_only,
            min_bbox_visib=cfg.min_bbox_visib,
            seed=cfg.seed,
            **common,
        )
    if cfg.source == "foundationpose":
        return FoundationPoseReader(cfg.root, **common)
    if cfg.source == "real275":
        return Real275Reader(cfg.root, cfg.split, pair_list=cfg.pair_list or None, **common)
    raise ValueError(f"source: {cfg.source!r} is not a reader; expected one of {READER_NAMES}")


__all__ = [
    "READERS",
    "BopReader",
    "DatasetLayoutError",
    "FoundationPoseReader",
    "PairReader",
    "Real275Reader",
    "open_reader",
]
