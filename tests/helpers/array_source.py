"""`ArraySource`: a pair source of random records made once (fake_model.random_batch).

Serving a record costs the host nothing, unlike the synthetic renderer: trainer tests that
time or count the loop's own work use it.
"""

from __future__ import annotations

from helpers.fake_model import random_batch


class ArraySource:
    """`n` random pair records of `cfg.data`'s crop size and 64 symmetry slots."""

    def __init__(self, cfg, n: int = 16):
        batch = random_batch(
            0, batch=n, size=cfg.data.crop_size, max_symmetries=cfg.data.max_symmetries
        )
        self.records = [{k: v[i] for k, v in batch.items()} for i in range(n)]

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> dict:
        return self.records[index]
