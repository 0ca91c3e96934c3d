"""`ViewSource`: random access to (reference view, query view, object) triples.

Every dataset reader and the synthetic generator is a `ViewSource`. Training reads pair
records from it (`source[i]`: the views cut by `make_pair_record` with the source's record
settings); evaluation wraps the same views (`eval.view_eval_source.ViewEvalSource`), cutting
them with its protocol's settings and keeping the full query view as the VSD test depth.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from .pairs import ObjectInfo, View, make_pair_record
from .record_settings import RecordSettings
from .skips import SkipCounter


@dataclass(frozen=True, eq=False)
class ViewPair:
    """One pair before cropping: full-resolution reference and query views of `obj`."""

    ref: View
    query: View
    obj: ObjectInfo


class ViewSource(ABC):
    """`len(source)` pairs; `view_pair(i)` (deterministic in i, or SampleSkipped); `source[i]` the
    pair record of those views under `source.settings`; `skips` counts what indexing left out."""

    settings: RecordSettings
    skips: SkipCounter

    @abstractmethod
    def __len__(self) -> int: ...

    @abstractmethod
    def view_pair(self, index: int) -> ViewPair:
        """The views of pair `index` (SampleSkipped when they cannot be read or made)."""

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        """The pair record of pair `index` (fields: o2a_jax.data.record)."""
        pair = self.view_pair(index)
        return make_pair_record(pair.ref, pair.query, pair.obj, self.settings)
