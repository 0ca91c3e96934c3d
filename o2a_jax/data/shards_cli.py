"""`python -m o2a_jax.data.shards_cli write` (`o2a-shards write`): a source's pair records into
shard files (`o2a_jax.data.shards`), with a manifest; an existing prefix is never overwritten.

    python -m o2a_jax.data.shards_cli write --source synthetic --out shards/ --num-shards 8 \
        --max-pairs 10000
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from o2a_jax.cli.common import EXIT_OK, bad_input, run_main, setup_logging

from ..config import ConfigError, apply_overrides, to_dict
from .config import DataConfig
from .readers import DatasetLayoutError
from .shards import RGB_CODECS, ShardFormatError, write_shards
from .source_factory import open_source


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m o2a_jax.data.shards_cli")
    sub = parser.add_subparsers(dest="command", required=True)
    w = sub.add_parser("write", help="write pair records of a source into shard files")
    w.add_argument("--source", required=True, help="synthetic or a reader name")
    w.add_argument("--root", default="", help="dataset folder (readers)")
    w.add_argument("--split", default=None, help="split (default: DataConfig default)")
    w.add_argument("--out", required=True, help="output folder")
    w.add_argument("--num-shards", type=int, required=True)
    w.add_argument("--max-pairs", type=int, default=0, help="0 = all pairs")
    w.add_argument("--rgb-codec", choices=RGB_CODECS, default="png")
    w.add_argument("--jpeg-quality", type=int, default=95)
    w.add_argument("--set", action="append", default=[], help="DataConfig override key=value")
    w.add_argument(
        "--prefix",
        default=None,
        help="shard file prefix (default: SOURCE-ROOTNAME), so sources can share --out",
    )
    args = parser.parse_args(argv)
    prefix = args.prefix or "-".join(p for p in (args.source, Path(args.root).name) if p)
    setup_logging()
    overrides = [f"root={args.root}", f"source={args.source}", *args.set]
    if args.split:
        overrides.append(f"split={args.split}")
    try:
        cfg = apply_overrides(DataConfig(), overrides)
        source = open_source(cfg)
    except (ConfigError, DatasetLayoutError, ShardFormatError) as err:
        return bad_input(err)
    try:
        manifest = _write(source, args, cfg, prefix)
    except ShardFormatError as err:
        return bad_input(err)
    print(f"{'shard':<40}{'records':>10}{'MiB':>10}")
    for f in manifest["shards"]:
        print(f"{f['file']:<40}{f['records']:>10}{f['bytes'] / 2**20:>10.2f}")
    print(f"{manifest['records']} records in {manifest['seconds']} s; skipped {manifest['skips']}")
    return EXIT_OK


def _write(source, args: argparse.Namespace, cfg, prefix: str) -> dict:
    return write_shards(
        source,
        args.out,
        args.num_shards,
        crop_size=cfg.crop_size,
        max_symmetries=cfg.max_symmetries,
        max_pairs=args.max_pairs,
        rgb_codec=args.rgb_codec,
        jpeg_quality=args.jpeg_quality,
        metadata={"data_config": to_dict(cfg)},
        prefix=prefix,
    )


def entry_point() -> None:
    """`o2a-shards` / `python -m o2a_jax.data.shards_cli`."""
    run_main(main)


if __name__ == "__main__":
    entry_point()
