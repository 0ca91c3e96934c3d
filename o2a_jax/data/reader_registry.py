"""The dataset reader registry: `DataConfig.source` names -> `PairReader` classes.

An entry is a class or a "module:Class" string imported on first use, so that reading the
names (`DataConfig.validate`, `--help`) imports no reader. Adding a reader is one entry here
(or `register_reader` from the user's own module before the config is built); training
(`data.source_factory.open_source`) and the shard writer reach it through `reader_class`.
"""

from __future__ import annotations

import importlib
from typing import Any

READERS: dict[str, Any] = {
    "bop": "o2a_jax.data.readers.bop:BopReader",
    "foundationpose": "o2a_jax.data.readers.foundationpose:FoundationPoseReader",
    "real275": "o2a_jax.data.readers.real275:Real275Reader",
}
"""Reader name -> class or "module:Class" (a `o2a_jax.data.readers.base.PairReader`)."""

BUILT_IN_SOURCES = ("synthetic", "shards")
"""`DataConfig.source` values that are not readers (the generator, a shard folder)."""


def register_reader(name: str, target: Any) -> None:
    """Add reader `name` (a PairReader class or "module:Class"); a taken name is refused."""
    if name in READERS or name in BUILT_IN_SOURCES:
        raise ValueError(f"reader {name!r}: the name is taken (known sources: {source_names()})")
    if not isinstance(target, (str, type)):
        raise TypeError(f"reader {name!r}: expected a class or 'module:Class', got {target!r}")
    READERS[name] = target


def reader_names() -> tuple[str, ...]:
    """The registered reader names, in registration order."""
    return tuple(READERS)


def source_names() -> tuple[str, ...]:
    """Every accepted `DataConfig.source`: the built-in ones, then the readers."""
    return (*BUILT_IN_SOURCES, *READERS)


def reader_class(name: str) -> type:
    """The class registered as `name`, imported now if it was given as "module:Class"."""
    if name not in READERS:
        raise ValueError(f"source: {name!r} is not a reader; expected one of {reader_names()}")
    target = READERS[name]
    if isinstance(target, str):
        module, _, attribute = target.partition(":")
        target = getattr(importlib.import_module(module), attribute)
    return target
