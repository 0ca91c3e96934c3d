"""Shard files of pair records: an indexed, memory-mapped, random-access container.

`format` (file layout, codecs, record bytes), `writer` (`ShardWriter`, `write_shards`),
`reader` (`ShardReader`, `ShardedPairSource`). The command line is `o2a_jax.data.shards_cli`
(`python -m o2a_jax.data.shards_cli write --source NAME --out DIR --num-shards N ...`, or
`o2a-shards write ...`).
"""

from .format import (
    FORMAT_VERSION,
    RGB_CODECS,
    SUFFIX,
    ShardFormatError,
    decode_record,
    encode_record,
    field_codecs,
    shard_name,
    shard_prefix,
)
from .reader import ShardedPairSource, ShardReader
from .writer import ShardWriter, write_shards

__all__ = [
    "FORMAT_VERSION",
    "RGB_CODECS",
    "SUFFIX",
    "ShardFormatError",
    "ShardReader",
    "ShardWriter",
    "ShardedPairSource",
    "decode_record",
    "encode_record",
    "field_codecs",
    "shard_name",
    "shard_prefix",
    "write_shards",
]
