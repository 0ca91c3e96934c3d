"""`python -m o2a_jax.cli.shards` (`o2a-shards`): shard files (`o2a_jax.data.shards`).

`write`: a source's pair records into shard files, with a manifest; a complete output is never
overwritten. Released folders convert through their readers (`--source bop` for OO3D-9D,
`foundationpose` for the GSO / Objaverse renders), with progress on stderr; a killed run rerun
with the same arguments keeps its finished shards; `--shards START:STOP` writes one range of
`--num-shards` per process, side by side, and the process completing the last shard writes the
manifest; other arguments than a partial run's are refused (`o2a_jax.data.shards.write_shards`).
`latents`: every shard's query VAE latents into sidecars
(o2a_jax.data.shards.latents) with the frozen VAE of `--init-from` (the weights the run starts
from), jitted over every local device; resumes a partial run, refuses sidecars written with
other weights. Training then reads them with `--set data.query_input=latents`.

    python -m o2a_jax.cli.shards write --source synthetic --out shards/ --num-shards 8 \
        --max-pairs 10000
    o2a-shards write --source bop --root ov9d --split train --out shards/ --num-shards 64 \
        --shards 0:16 --set pairing=random_in_scene --set single_object_only=true \
        --set min_bbox_visib=50     # and 16:32, 32:48, 48:64 in three other processes
    python -m o2a_jax.cli.shards latents --config configs/sd15 \
        --init-from v1-5-pruned-emaonly.safetensors shards/
"""

from __future__ import annotations

import argparse
import re
import time
from collections.abc import Sequence
from pathlib import Path

from o2a_jax.command import EXIT_OK, bad_input, run_main, setup_logging
from o2a_jax.config import ConfigError, apply_overrides, to_dict
from o2a_jax.data.config import DataConfig
from o2a_jax.data.readers import DatasetLayoutError
from o2a_jax.data.shards import RGB_CODECS, ShardFormatError, check_shard_range, write_shards
from o2a_jax.data.shards.reader import ShardedPairSource
from o2a_jax.data.source_factory import open_source


def _latents_parser(sub) -> None:
    p = sub.add_parser("latents", help="store every shard's query VAE latents beside it")
    p.add_argument("shards", nargs="+", help="a shard folder or shard files")
    p.add_argument("--config", required=True, help="experiment config (name or configs/NAME.py)")
    p.add_argument(
        "--init-from",
        required=True,
        help="the run's weights: as train.py --init-from, or a train.py work directory",
    )
    p.add_argument("--set", action="append", default=[], help="experiment override key=value")
    p.add_argument("--batch-per-device", type=int, default=8, help="crops per device per call")


def _write_parser(sub) -> None:
    w = sub.add_parser("write", help="write pair records of a source into shard files")
    w.add_argument("--source", required=True, help="synthetic or a reader name")
    w.add_argument("--root", default="", help="dataset folder (readers)")
    w.add_argument("--split", default=None, help="split (default: DataConfig default)")
    w.add_argument("--out", required=True, help="output folder")
    w.add_argument("--num-shards", type=int, required=True)
    w.add_argument(
        "--shards",
        type=_shard_range,
        default=None,
        metavar="START:STOP",
        help="write shards START..STOP-1 only (default: all), one range per process",
    )
    w.add_argument(
        "--progress-seconds", type=float, default=5.0, help="progress line at most this often"
    )
    w.add_argument("--max-pairs", type=int, default=0, help="0 = all pairs")
    w.add_argument("--rgb-codec", choices=RGB_CODECS, default="png")
    w.add_argument("--jpeg-quality", type=int, default=95)
    w.add_argument("--set", action="append", default=[], help="DataConfig override key=value")
    w.add_argument(
        "--prefix",
        default=None,
        help="shard file prefix (default: SOURCE-ROOTNAME), so sources can share --out",
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m o2a_jax.cli.shards")
    sub = parser.add_subparsers(dest="command", required=True)
    _latents_parser(sub)
    _write_parser(sub)
    args = parser.parse_args(argv)
    setup_logging()
    return _latents(args) if args.command == "latents" else _write_command(args)


def _write_command(args: argparse.Namespace) -> int:
    prefix = args.prefix or "-".join(p for p in (args.source, Path(args.root).name) if p)
    overrides = [f"root={args.root}", f"source={args.source}", *args.set]
    if args.split:
        overrides.append(f"split={args.split}")
    t0 = time.perf_counter()
    try:
        check_shard_range(args.shards, args.num_shards)  # before the source's index is built
        cfg = apply_overrides(DataConfig(), overrides)
        manifest = _write(open_source(cfg), args, cfg, prefix)
    except (ConfigError, DatasetLayoutError, ShardFormatError) as err:
        return bad_input(err)
    seconds = time.perf_counter() - t0
    if manifest is None:
        start, stop = args.shards
        print(f"{prefix}: shards {start}:{stop} written in {seconds:.1f} s; other shards are not "
              "complete yet (the process that completes the last writes the manifest)")  # fmt: skip
        return EXIT_OK
    print(f"{'shard':<40}{'records':>10}{'MiB':>10}")
    for f in manifest["shards"]:
        print(f"{f['file']:<40}{f['records']:>10}{f['bytes'] / 2**20:>10.2f}")
    print(f"{manifest['records']} records (this run: {seconds:.1f} s); skipped {manifest['skips']}")
    return EXIT_OK


def _shard_range(text: str) -> tuple[int, int]:
    """`START:STOP` -> (START, STOP); checked against --num-shards by `write_shards`."""
    match = re.fullmatch(r"(\d+):(\d+)", text)
    if not match:
        raise argparse.ArgumentTypeError(f"expected START:STOP (two integers), got {text!r}")
    return int(match[1]), int(match[2])


def _write(source, args: argparse.Namespace, cfg, prefix: str) -> dict | None:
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
        shards=args.shards,
        progress_every_s=args.progress_seconds,
    )


def _latents(args: argparse.Namespace) -> int:
    from o2a_jax.data.shards.latents import write_query_latents
    from o2a_jax.experiment import load_experiment
    from o2a_jax.inference.query_latents import QueryLatentEncoder, load_vae_params

    try:
        cfg = apply_overrides(load_experiment(args.config)[1], args.set)
        paths = args.shards[0] if len(args.shards) == 1 else args.shards
        shards = ShardedPairSource(paths).shards
        vae = load_vae_params(args.init_from, cfg.model)
        encoder = QueryLatentEncoder(cfg.model, vae, batch_per_device=args.batch_per_device)
    except (ConfigError, ShardFormatError, FileNotFoundError, ValueError) as err:
        return bad_input(err)  # the config, the shards or the weights (strict loading)
    try:
        summary = write_query_latents(shards, encoder, encoder.info())
    except ShardFormatError as err:
        return bad_input(err)
    print(
        f"{summary['shards']} shards: {summary['written']} sidecars written, {summary['kept']} "
        f"already complete; {summary['records_encoded']} records encoded in "
        f"{summary['seconds']} s (VAE {encoder.fingerprint})"
    )
    return EXIT_OK


def entry_point() -> None:
    """`o2a-shards` / `python -m o2a_jax.cli.shards`."""
    run_main(main)


if __name__ == "__main__":
    entry_point()
