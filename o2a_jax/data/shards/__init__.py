"""Shard files of pair records: an indexed, memory-mapped, random-access container.

`format` (file layout, codecs, record bytes), `writer` (`ShardWriter`; `write_shards`, resumable
and run one shard range per process), `reader` (`ShardReader`, `ShardedPairSource`). The command
line is `o2a_jax.cli.shards` (`python -m o2a_jax.cli.shards write --source NAME --out
DIR --num-shards N [--shards START:STOP] ...`, or `o2a-shards write ...`).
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
from .writer import ConversionRefused, ShardWriter, check_shard_range, write_shards

__all__ = [
    "ConversionRefused",
    "FORMAT_VERSION",
    "RGB_CODECS",
    "SUFFIX",
    "ShardFormatError",
    "ShardReader",
    "ShardWriter",
    "ShardedPairSource",
    "check_shard_range",
    "decode_record",
    "encode_record",
    "field_codecs",
    "shard_name",
    "shard_prefix",
    "write_shards",
]
