"""Pair sources for the shard, loader and conversion tests. Module-level and picklable, so that
grain worker processes and subprocess scripts import them from here, never from a test module."""

import os
import signal

from helpers.records import tiny_record
from o2a_jax.data.skips import ANNOTATION_INVALID, SampleSkipped, SkipCounter


class ListSource:
    """Records by index from any sequence (a list, a ShardedPairSource); indices in `bad` raise
    SampleSkipped. `skips`: what the source skipped while indexing (a reader's counter), or None."""

    def __init__(self, records, bad=(), skips: SkipCounter | None = None):
        self.records, self.bad, self.skips = records, frozenset(bad), skips

    def __len__(self):
        return len(self.records)

    def __getitem__(self, i):
        if i in self.bad:
            raise SampleSkipped(ANNOTATION_INVALID, f"pair {i}")
        return self.records[i]


class BreaksAt:
    """`source` whose pair `at` first calls `action(at)`: an injected failure or a SIGKILL."""

    def __init__(self, source, at, action):
        self.source, self.at, self.action = source, at, action

    def __len__(self):
        return len(self.source)

    def __getitem__(self, i):
        if i == self.at:
            self.action(i)
        return self.source[i]


def truncated(i):
    """Raise the error a shard reader raises for a truncated payload, naming record `i`."""
    raise ValueError(f"record {i} of broken.o2ashard: payload truncated")


def sigkill(i):
    """SIGKILL this process (at pair `i`)."""
    os.kill(os.getpid(), signal.SIGKILL)


def broken_at(n, broken):
    """`n` tiny records (helpers.records.tiny_record); index `broken` raises a ValueError naming
    it."""
    return BreaksAt(ListSource([tiny_record(i) for i in range(n)]), broken, truncated)
