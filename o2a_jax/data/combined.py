"""Several pair sources read as one: the official combined training set.

The official run concatenates OO3D-9D (BOP layout), GSO and Objaverse (FoundationPose layout)
into one dataset that the sampler shuffles as a whole; `CombinedSource` is that concatenation
(index i goes to the member holding it), and the loader's shuffle permutes over all members.
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence

from .skips import SkipCounter


class CombinedSource:
    """Concatenation of named pair sources, in order.

    Args:
      members: (name, source) pairs; each source supports `len` and `[i]` and yields records of
        the same shapes (opened with one config's record settings).
    """

    def __init__(self, members: Sequence[tuple[str, object]]) -> None:
        if not members:
            raise ValueError("CombinedSource: expected at least one member source")
        self.names = [name for name, _ in members]
        self.members = [source for _, source in members]
        self._starts = [0]
        for source in self.members:
            self._starts.append(self._starts[-1] + len(source))
        self.skips = SkipCounter()
        for name, source in members:  # index-time skips of each member, under its name
            counter = getattr(source, "skips", None)
            if isinstance(counter, SkipCounter):
                self.skips.update({f"{name}: {r}": c for r, c in counter.as_dict().items()})

    @property
    def counts(self) -> dict[str, int]:
        """{member name: pairs}."""
        return {n: len(s) for n, s in zip(self.names, self.members, strict=True)}

    def __len__(self) -> int:
        return self._starts[-1]

    def __getitem__(self, index: int):
        if not 0 <= index < len(self):
            raise IndexError(f"combined source: index {index} out of range [0, {len(self)})")
        member = bisect.bisect_right(self._starts, index) - 1
        return self.members[member][index - self._starts[member]]

    def summary(self) -> str:
        """One log line: pairs per member and the total."""
        parts = ", ".join(f"{n} {c} pairs" for n, c in self.counts.items())
        return f"combined source: {parts}; total {len(self)}"
