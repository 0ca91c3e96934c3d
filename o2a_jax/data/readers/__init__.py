"""Dataset readers: random-access pair-record sources over datasets on disk.

`open_reader(cfg)` builds the reader that `cfg.source` names in o2a_jax.data.reader_registry
(one entry per reader). Every reader: `len(r)`, `r[i]` -> pair record (or SampleSkipped),
`r.model_points(obj_id)` (N, 3) metres, `r.models_info()`, `r.skips` (index-time skips).
"""

from __future__ import annotations

from ..config import DataConfig
from ..reader_registry import reader_class
from ._io import DatasetLayoutError
from .base import PairReader
from .bop import BopReader
from .foundationpose import FoundationPoseReader
from .real275 import Real275Reader


def open_reader(cfg: DataConfig) -> PairReader:
    """The reader registered as `cfg.source`, built from cfg by its `from_config`."""
    return reader_class(cfg.source).from_config(cfg)


__all__ = [
    "BopReader",
    "DatasetLayoutError",
    "FoundationPoseReader",
    "PairReader",
    "Real275Reader",
    "open_reader",
]
