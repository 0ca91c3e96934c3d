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
    """The reader named by `cfg.source` (`READERS`), built from cfg by its `from_config`."""
    if cfg.source not in READERS:
        raise ValueError(f"source: {cfg.source!r} is not a reader; expected one of {READER_NAMES}")
    return READERS[cfg.source].from_config(cfg)


__all__ = [
    "READERS",
    "BopReader",
    "DatasetLayoutError",
    "FoundationPoseReader",
    "PairReader",
    "Real275Reader",
    "open_reader",
]
