"""`open_source(cfg)`: the pair source a `DataConfig` names, one place for every kind.

The synthetic generator, a shard folder (o2a_jax.data.shards), a dataset reader
(o2a_jax.data.readers, by its name in data.reader_registry) or the concatenation of `cfg.sources`
(o2a_jax.data.combined); each yields pair records by index (`loader.PairSource`), cut with the
config's record settings. The loader (o2a_jax.data.loader) only batches them.
"""

from __future__ import annotations

import logging

from .loader import PairSource, Record

log = logging.getLogger(__name__)


class _Head:
    """The first `count` pairs of a source."""

    def __init__(self, source: PairSource, count: int) -> None:
        self.source, self.count = source, min(count, len(source))
        self.skips = getattr(source, "skips", None)

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, index: int) -> Record:
        if not 0 <= index < self.count:
            raise IndexError(f"index {index} out of range [0, {self.count})")
        return self.source[index]


def open_source(cfg) -> PairSource:
    """The pair source a `DataConfig` names: synthetic generator, shard folder, reader, or the
    concatenation of `cfg.sources` (o2a_jax.data.combined). Logs the pairs per member (per
    shard prefix for a shard folder)."""
    if cfg.sources:
        from .combined import CombinedSource

        members = [
            (member.label, open_source(cfg.member(i))) for i, member in enumerate(cfg.sources)
        ]
        combined = CombinedSource(members)
        log.info(combined.summary())
        return combined
    if cfg.source == "synthetic":
        from .synthetic.generator import SyntheticPairSource

        source = SyntheticPairSource(cfg.synthetic, split=cfg.split, settings=cfg)
    elif cfg.source == "shards":
        from .shards import ShardedPairSource, ShardFormatError

        source = ShardedPairSource(cfg.root, query_input=cfg.query_input)
        log.info(
            "shards in %s: %s", cfg.root, ", ".join(f"{k} {v}" for k, v in source.counts.items())
        )
        if (source.crop_size, source.max_symmetries) != (cfg.crop_size, cfg.max_symmetries):
            raise ShardFormatError(
                f"{cfg.root}: shards hold crop_size {source.crop_size} / max_symmetries "
                f"{source.max_symmetries}, the config expects {cfg.crop_size} / "
                f"{cfg.max_symmetries}"
            )
    else:
        from .readers import open_reader

        return open_reader(cfg)  # applies cfg.max_pairs itself
    return _Head(source, cfg.max_pairs) if cfg.max_pairs else source
