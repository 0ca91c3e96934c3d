"""Convert weights between torch-layout files and o2a-jax orbax checkpoints.

Into an orbax checkpoint directory (`o2a_jax.convert.checkpoint` layout):

    python -m o2a_jax.convert --from one2any --input one2any.ckpt --config sd15 --out ckpt/
    python -m o2a_jax.convert --from compvis --input v1-5-pruned-emaonly.safetensors \\
        --config sd15 --out sd15_init/ [--seed 0]
    python -m o2a_jax.convert --from diffusers --input vae/diffusion_pytorch_model.safetensors \\
        --input-unet unet/diffusion_pytorch_model.safetensors --config sd15 --out sd15_init/

`one2any` converts a whole official checkpoint (`{"model": ...}`, `module.` prefix stripped;
one trained with `--dino` holds its DINOv2 under `dino.`).
`compvis` / `diffusers` fill the VAE encoder and UNet of a freshly initialised model (`--seed`)
from Stable Diffusion 1.5; every other part keeps its initialisation. A model with
`--set query_features=vae+dinov2` also needs `--input-dinov2 dinov2_vitl14_pretrain.pth` (the
DINOv2 hub weights, o2a_jax.convert.dinov2). `--ignore-prefix P` (repeatable) drops source keys
starting with P; anything else unexpected is an error.

Back to a torch-layout file (official One2Any key names; `.ckpt`/`.pth` need the torch extra):

    python -m o2a_jax.convert --to torch --input ckpt/ --out one2any.safetensors

`--config` is a preset name (`o2a_jax.models.config.PRESETS`) or a JSON file holding either
`ModelConfig` fields or the official hyperparameter names (a parity fixture's config.json);
`--set key=value` overrides fields.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from o2a_jax.command import EXIT_OK, bad_input, run_main, setup_logging
from o2a_jax.config import add_override_flag, apply_overrides, from_dict
from o2a_jax.convert import checkpoint, dinov2, formats, pipeline
from o2a_jax.models.config import PRESETS, ModelConfig, preset

logger = logging.getLogger("o2a_jax.convert")


def resolve_config(spec: str, overrides: list[str]) -> ModelConfig:
    """A preset name, or a JSON file of ModelConfig fields / official hyperparameter names."""
    if spec in PRESETS:
        cfg = preset(spec)
    else:
        path = Path(spec)
        if not path.is_file():
            raise ValueError(
                f"--config: {spec!r} is neither a preset {sorted(PRESETS)} nor a JSON file"
            )
        data = json.loads(path.read_text())
        fields = set(ModelConfig.__dataclass_fields__)
        cfg = (
            from_dict(ModelConfig, data) if set(data) <= fields else ModelConfig.from_official(data)
        )
    return apply_overrides(cfg, overrides)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m o2a_jax.convert",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    direction = p.add_mutually_exclusive_group(required=True)
    direction.add_argument(
        "--from",
        dest="source",
        choices=("one2any", "compvis", "diffusers"),
        help="layout of --input; writes an orbax checkpoint directory to --out",
    )
    direction.add_argument(
        "--to", dest="target", choices=("torch",), help="read the orbax directory --input"
    )
    p.add_argument("--input", required=True, help="source file (diffusers: the VAE file)")
    p.add_argument("--input-unet", help="diffusers only: the UNet file")
    p.add_argument(
        "--input-dinov2", help="compvis / diffusers: the DINOv2 hub weights (vae+dinov2 models)"
    )
    p.add_argument("--out", required=True, help="new checkpoint directory, or a weight file")
    p.add_argument("--config", help="preset name or JSON file (required with --from)")
    add_override_flag(p, "unet_model_channels=64 (a model config field)")
    p.add_argument("--ignore-prefix", action="append", default=[], metavar="P")
    p.add_argument("--seed", type=int, default=0, help="init seed of the non-SD parts")
    return p


def _to_orbax(args: argparse.Namespace) -> str:
    if args.config is None:
        raise ValueError("--config: required when converting --from a torch layout")
    cfg = resolve_config(args.config, args.overrides)
    if args.input_unet is not None and args.source != "diffusers":
        raise ValueError("--input-unet: only used with --from diffusers")
    if args.source == "one2any":
        if args.input_dinov2 is not None:
            raise ValueError("--input-dinov2: an official checkpoint holds its DINOv2 already")
        sd = formats.load_state_dict(args.input, to_float32=True)
        variables, extras = pipeline.official_to_variables(
            sd, cfg, ignore_prefixes=args.ignore_prefix
        )
    else:
        dinov2.check_needs(cfg, args.input_dinov2, "--input-dinov2")
        logger.info("initialising a fresh model (seed %d)", args.seed)
        fresh = pipeline.init_variables(cfg, args.seed)
        variables, extras = pipeline.load_sd_pretrained(
            fresh,
            cfg,
            args.source,
            args.input,
            unet_path=args.input_unet,
            ignore_prefixes=args.ignore_prefix,
        )
        if args.input_dinov2 is not None:
            variables = dinov2.load_dinov2_pretrained(variables, cfg, args.input_dinov2)
    checkpoint.save_converted(args.out, variables, cfg, torch_extras=extras)
    return f"{args.source} {args.input} -> orbax checkpoint {args.out}"


def _to_torch(args: argparse.Namespace) -> str:
    for name in ("config", "input_unet", "input_dinov2"):
        if getattr(args, name) is not None:
            raise ValueError(f"--{name.replace('_', '-')}: not used with --to torch")
    if args.ignore_prefix or args.overrides:
        raise ValueError("--ignore-prefix / --set: not used with --to torch")
    saved = checkpoint.load_converted(args.input)
    cfg = from_dict(ModelConfig, saved.config)
    state_dict = pipeline.variables_to_official(saved.variables, cfg, saved.torch_extras)
    formats.save_state_dict(args.out, state_dict)
    return f"orbax checkpoint {args.input} -> {len(state_dict)} tensors in {args.out}"


def main(argv: list[str] | None = None) -> int:
    """Run one conversion; prints a one-line summary. Returns the exit status."""
    args = _parser().parse_args(argv)
    setup_logging()
    start = time.perf_counter()
    try:
        summary = _to_orbax(args) if args.source else _to_torch(args)
    except (ValueError, FileNotFoundError, ImportError) as err:  # bad input: message, no trace
        return bad_input(err)
    print(f"{summary} ({time.perf_counter() - start:.1f} s)")
    return EXIT_OK


def entry_point() -> None:
    """`o2a-convert` / `python -m o2a_jax.convert`."""
    run_main(main)


if __name__ == "__main__":
    entry_point()
