"""`PairReader`: the base of every dataset reader, a `ViewSource` over an index of pairs.

`reader.view_pair(i)` reads the views of pair `i` and `reader[i]` is their pair record
(deterministic: the same index always gives the same record), either may raise `SampleSkipped`;
`len(reader)` is the number of pairs. Problems found while indexing the dataset (a broken
annotation entry) are counted in `reader.skips`. `reader.accept_unit_mismatch` reads a depth PNG
that is not 16-bit as it is (`depth_16_bit`) and turns the unit checks into warnings.
"""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import skips
from ..record_settings import RecordSettings
from ..skips import SampleSkipped, SkipCounter
from ..view_source import ViewPair, ViewSource
from .validate import depth_png_problem


@dataclass(frozen=True)
class DroppedTarget:
    """An annotated instance (or a listed pair's query) left out of the index, with its ids.

    scene: the scene folder name; im_id, obj_id: the query image and object; reason: a
    `o2a_jax.data.skips` constant; detail: which file and field; visib_fract: the instance's
    visible fraction where readable (BOP), else None.
    """

    scene: str
    im_id: int
    obj_id: int
    reason: str
    detail: str = ""
    visib_fract: float | None = None


class PairReader(ViewSource):
    """Base class: pairs list, record settings, model access.

    Subclasses fill `self._pairs` (any per-pair key) and implement `_view_pair(pair)`,
    `model_points(obj_id)` and `models_info()`.
    """

    name = "reader"

    def __init__(
        self,
        *,
        settings: RecordSettings | None,
        max_pairs: int = 0,
        accept_unit_mismatch: bool = False,
    ) -> None:
        self.settings = RecordSettings() if settings is None else settings.record_settings()
        self.max_pairs = max_pairs
        self.accept_unit_mismatch = accept_unit_mismatch
        self.skips = SkipCounter()
        self._pairs: list = []

    @classmethod
    @abstractmethod
    def from_config(cls, cfg: Any) -> PairReader:
        """The reader of a `DataConfig` (its root, split and reader fields, record settings)."""

    @staticmethod
    def _common(cfg: Any) -> dict[str, Any]:
        """The keyword arguments every reader takes from a `DataConfig`."""
        return {"settings": cfg.record_settings(), "max_pairs": cfg.max_pairs}

    def _finish_index(self) -> None:
        if self.max_pairs:
            self._pairs = self._pairs[: self.max_pairs]

    def depth_16_bit(self, depth_png: np.ndarray, path) -> np.ndarray:
        """`depth_png` (read from `path`) under the 16-bit depth rule (BOP and NOCS store
        uint16): SampleSkipped DEPTH_NOT_16_BIT naming the file unless `accept_unit_mismatch`."""
        problem = depth_png_problem(depth_png, path)
        if problem and not self.accept_unit_mismatch:
            reason = skips.DEPTH_NOT_16_BIT
            raise SampleSkipped(reason, problem + " (--accept-unit-mismatch reads it)")
        return depth_png

    @property
    def pairs(self) -> tuple:
        """The indexed pairs in order, each the reader's own key (a BOP (ref, query) pair of
        instances, a FoundationPose frame and object, ...)."""
        return tuple(self._pairs)

    def __len__(self) -> int:
        return len(self._pairs)

    def view_pair(self, index: int) -> ViewPair:
        if not 0 <= index < len(self._pairs):
            raise IndexError(f"{self.name}: pair index {index} out of range [0, {len(self)})")
        return self._view_pair(self._pairs[index])

    @abstractmethod
    def _view_pair(self, pair) -> ViewPair:
        """The views of one entry of `self._pairs` (or SampleSkipped)."""

    @abstractmethod
    def model_points(self, obj_id: int) -> np.ndarray:
        """(N, 3) float32 model vertices of `obj_id`, metres, model frame."""

    @abstractmethod
    def models_info(self) -> dict[int, dict]:
        """BOP-style models_info entries (mm) by object id."""
