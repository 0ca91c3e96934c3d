"""Counted sample skips: one exception type for "this sample cannot be used", and a tally.

A data source raises `SampleSkipped(reason, detail)` for a sample it cannot turn into a pair
record (unreadable image, a mask with too few pixels, a broken annotation...). The run goes on:
readers, the shard writer and the loader count the reason in a `SkipCounter` and report a summary
line at the end. Reasons are short fixed strings (the constants below); `detail` says which file
or frame.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from collections.abc import Mapping

log = logging.getLogger(__name__)

# Reasons (stable strings: they appear in logs, loader state and shard manifests).
REF_TOO_FEW_PIXELS = "ref_too_few_pixels"
QUERY_TOO_FEW_PIXELS = "query_too_few_pixels"
REF_DEGENERATE = "ref_degenerate_extent"
CROP_EMPTY = "crop_window_empty"
SYMMETRIES_OVER_PADDING = "symmetries_over_padding"
IMAGE_UNREADABLE = "image_unreadable"
SHAPE_MISMATCH = "image_shape_mismatch"
ANNOTATION_INVALID = "annotation_invalid"
OCCLUDED = "occluded"
OBJECT_NOT_VISIBLE = "object_not_visible"
DEPTH_NOT_16_BIT = "depth_not_16_bit"
"""A view whose depth PNG is not 16-bit (its units are lost; `PairReader.depth_16_bit`)."""
UNATTRIBUTED_LINE = "pair_line_without_object"
"""A broken pair-list line whose model name is unreadable or names no listed object (Real275):
counted, never a failure row of an object it cannot be attributed to."""


class SampleSkipped(Exception):
    """A sample that cannot become a pair record; `reason` is one of this module's constants."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


class SkipCounter:
    """Thread-safe tally of skip reasons (JSON-able via `as_dict`; pickled as its counts)."""

    def __init__(self, counts: Mapping[str, int] | None = None) -> None:
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter(dict(counts or {}))

    def __reduce__(self) -> tuple:
        """(class, (counts,)): the lock is not picklable, a copy gets its own."""
        return type(self), (self.as_dict(),)

    def add(self, reason: str, detail: str = "", count: int = 1) -> None:
        """Count `count` skips for `reason`; the first of each reason is logged with `detail`."""
        with self._lock:
            first = reason not in self._counts
            self._counts[reason] += count
        if first:
            log.warning("skipping sample (%s): %s", reason, detail or "-")

    def update(self, counts: Mapping[str, int]) -> None:
        """Add another tally (e.g. a batch's skips) to this one."""
        with self._lock:
            self._counts.update(dict(counts))

    def as_dict(self) -> dict[str, int]:
        """Counts by reason, sorted by reason."""
        with self._lock:
            return dict(sorted(self._counts.items()))

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def summary(self, what: str = "samples") -> str:
        """One line, e.g. `skipped 3 samples: image_unreadable=1, occluded=2`."""
        counts = self.as_dict()
        if not counts:
            return f"skipped 0 {what}"
        parts = ", ".join(f"{k}={v}" for k, v in counts.items())
        return f"skipped {sum(counts.values())} {what}: {parts}"
