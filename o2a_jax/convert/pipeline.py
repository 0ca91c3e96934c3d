"""End-to-end conversions: weight files -> One2Any Flax variables -> weight files.

* `official_to_variables`: an official One2Any state dict (all keys) -> {"params", "batch_stats"}
  plus the *torch extras*: the entries the Flax variables do not hold (the unused
  `post_quant_conv`, BatchNorm `num_batches_tracked` counters, the positional table as stored),
  kept so that `variables_to_official` reproduces the source state dict exactly.
* `load_sd_state_dict`: a Stable-Diffusion-1.5 checkpoint in the CompVis (one file) or diffusers
  (VAE file + UNet file) layout -> its VAE-encoder/UNet part in One2Any key names.
* `sd_partial_variables` + `merge_pretrained`: that part -> the `vae` and `unet` subtrees of a
  freshly initialised model, everything else keeping its initialisation (how training starts
  from the SD prior).

Key renaming lives in `sd_layouts` (SD layouts) and `keys` / `torch_layout` (One2Any torch keys
<-> Flax paths); file formats in `formats`. Every step is strict and reports all offenders at once.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np
from flax import traverse_util

from o2a_jax.convert import formats, keys, sd_layouts
from o2a_jax.convert.torch_layout import flax_to_torch_state_dict, torch_state_dict_to_flax
from o2a_jax.models.config import ModelConfig
from o2a_jax.models.structure import host_init

# Flax top-level modules filled from Stable Diffusion (keys.PREFIX_RULES: VAE encoder and
# quant_conv -> "vae", diffusion_model -> "unet").
SD_TOP_LEVEL: tuple[str, ...] = ("vae", "unet")
SDLayout = Literal["compvis", "diffusers"]


def init_variables(config: ModelConfig, seed: int = 0) -> dict[str, Any]:
    """Freshly initialised {"params", "batch_stats"} of `One2Any(config)` as numpy arrays.

    Drawn on the host by `models.structure.host_init` (the modules' own distributions, no XLA
    compilation: a jitted init of the full model takes minutes on a small CPU).
    """
    variables = host_init(config, seed)
    return {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}


def _is_extra(key: str) -> bool:
    if key in keys.CONSTANT_BUFFERS:
        return True
    module, _, _ = key.rpartition(".")
    return bool(module) and keys.ignore_reason(key) is not None


def official_to_variables(
    state_dict: Mapping[str, np.ndarray],
    config: ModelConfig,
    *,
    ignore_prefixes: Sequence[str] = (),
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Official One2Any torch-layout state dict -> (Flax variables, torch extras).

    `ignore_prefixes` drops further keys (opt-in); they are not kept as extras. Raises
    `torch_layout.ConversionError` listing every unknown, missing or mis-shaped entry.
    """
    variables = torch_state_dict_to_flax(state_dict, config, ignore_prefixes=tuple(ignore_prefixes))
    extras = {
        k: np.asarray(v)
        for k, v in state_dict.items()
        if _is_extra(k) and not k.startswith(tuple(ignore_prefixes))
    }
    return variables, extras


def variables_to_official(
    variables: Mapping[str, Any],
    config: ModelConfig,
    torch_extras: Mapping[str, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """Flax variables -> official One2Any state dict; `torch_extras` override/add entries.

    Without extras, `num_batches_tracked` is 0, the positional table is recomputed and
    `post_quant_conv` is absent (the official code loads with strict=False).
    """
    out = flax_to_torch_state_dict(variables, config)
    out.update({k: np.asarray(v) for k, v in (torch_extras or {}).items()})
    return out


def load_sd_state_dict(
    layout: SDLayout,
    path: str | os.PathLike[str],
    config: ModelConfig,
    *,
    unet_path: str | os.PathLike[str] | None = None,
    ignore_prefixes: Sequence[str] = (),
) -> dict[str, np.ndarray]:
    """Read an SD-1.5 checkpoint and return its VAE-encoder + UNet part in One2Any key names.

    Args:
      layout: "compvis" (`path`: one `.ckpt`/`.safetensors`, LatentDiffusion keys) or
        "diffusers" (`path`: `vae/diffusion_pytorch_model.safetensors`, `unet_path`:
        `unet/diffusion_pytorch_model.safetensors`).
      config: decides the diffusers index arithmetic (levels, res blocks, attention levels).
      ignore_prefixes: further source keys to drop (opt-in).

    Returns:
      float32 arrays in torch layouts under One2Any keys (`encoder.encoder_vq.*`,
      `encoder.unet.unet.diffusion_model.*`); fp16/bf16 files are upcast exactly.
    """
    if layout == "compvis":
        if unet_path is not None:
            raise ValueError("unet_path: only the diffusers layout has a separate UNet file")
        sd = formats.load_state_dict(path, to_float32=True)
        return sd_layouts.compvis_to_one2any(sd, ignore_prefixes=ignore_prefixes)
    if layout == "diffusers":
        if unet_path is None:
            raise ValueError("unet_path: the diffusers layout needs the UNet file as well")
        vae = formats.load_state_dict(path, to_float32=True)
        unet = formats.load_state_dict(unet_path, to_float32=True)
        compvis = sd_layouts.diffusers_to_compvis(
            vae, unet, config, ignore_prefixes=ignore_prefixes
        )
        return sd_layouts.compvis_to_one2any(compvis)
    raise ValueError(f"layout: expected 'compvis' or 'diffusers', got {layout!r}")


def sd_partial_variables(
    sd_state_dict: Mapping[str, np.ndarray],
    config: ModelConfig,
    fresh_variables: Mapping[str, Any],
) -> dict[str, Any]:
    """The `vae` and `unet` variable subtrees built from an SD part in One2Any key names.

    `fresh_variables` supplies the expected keys and shapes (and the values of the non-SD entries
    the converter needs to see a whole model; those are not returned). The SD part must hold
    exactly the model's VAE-encoder and UNet keys (`post_quant_conv` may be present or not; the
    model does not use it): any unknown, missing or mis-shaped key raises one `LayoutError`.
    """
    given = {
        k: v
        for k, v in sd_state_dict.items()
        if not k.startswith(sd_layouts.ONE2ANY_OPTIONAL_PREFIXES)
    }
    return partial_variables(
        given,
        config,
        fresh_variables,
        sd_layouts.ONE2ANY_SD_PREFIXES,
        SD_TOP_LEVEL,
        what="SD weights vs the model",
    )


def partial_variables(
    given: Mapping[str, np.ndarray],
    config: ModelConfig,
    fresh_variables: Mapping[str, Any],
    prefixes: tuple[str, ...],
    top_level: Sequence[str],
    *,
    what: str,
) -> dict[str, Any]:
    """The `top_level` variable subtrees built from `given` (One2Any torch keys), which must
    hold exactly the model's keys under `prefixes`, with their shapes (one `LayoutError`
    listing every unknown, missing and mis-shaped key, headed by `what`); `fresh_variables`
    supplies the expected keys and the other entries the converter needs to see a whole
    model."""
    reference = flax_to_torch_state_dict(fresh_variables, config)
    wanted = {k: v.shape for k, v in reference.items() if k.startswith(prefixes)}
    sd_layouts.check_against_reference(given, wanted, what=what)
    variables = torch_state_dict_to_flax({**reference, **given}, config)
    return {
        collection: {k: tree[k] for k in top_level if k in tree}
        for collection, tree in variables.items()
    }


def merge_pretrained(
    fresh_variables: Mapping[str, Any],
    partial_variables: Mapping[str, Any],
    expected_top_level: Sequence[str] = SD_TOP_LEVEL,
) -> dict[str, Any]:
    """`fresh_variables` with exactly the top-level subtrees `expected_top_level` replaced.

    Args:
      fresh_variables: a whole model's {"params", "batch_stats"}.
      partial_variables: {"params": {name: subtree}, ...}; its params must hold exactly the
        names in `expected_top_level`; other collections may hold a subset of them.
      expected_top_level: the subtree names to replace (default: "vae", "unet").

    Returns:
      A new variables dict; every other subtree is the very object of `fresh_variables`.

    Raises:
      ValueError: listing every unexpected/missing subtree and, inside the replaced subtrees,
        every leaf whose path, shape or dtype differs from the fresh one.
    """
    expected = tuple(expected_top_level)
    problems = []
    unknown_collections = sorted(set(partial_variables) - set(fresh_variables))
    if unknown_collections:
        problems.append(f"collections not in the model: {unknown_collections}")
    if "params" not in partial_variables:
        problems.append("partial_variables has no 'params' collection")
    out = {c: dict(tree) for c, tree in fresh_variables.items()}
    for collection, tree in partial_variables.items():
        if collection not in fresh_variables:
            continue
        names = set(tree)
        extra = sorted(names - set(expected))
        lacking = sorted(set(expected) - names) if collection == "params" else []
        if extra:
            problems.append(f"{collection}: subtrees not expected: {extra} (expected {expected})")
        if lacking:
            problems.append(f"{collection}: expected subtrees missing: {lacking}")
        for name in sorted(names & set(expected)):
            if name not in fresh_variables[collection]:
                problems.append(f"{collection}/{name}: not a subtree of the model")
                continue
            new = traverse_util.flatten_dict(dict(tree[name]), sep="/")
            old = traverse_util.flatten_dict(dict(fresh_variables[collection][name]), sep="/")
            where = f"{collection}/{name}/"
            problems += [f"{where}{p}: not in the model" for p in sorted(set(new) - set(old))]
            problems += [f"{where}{p}: missing" for p in sorted(set(old) - set(new))]
            for p in sorted(set(new) & set(old)):
                a, b = new[p], old[p]
                if tuple(np.shape(a)) != tuple(np.shape(b)) or np.dtype(a.dtype) != np.dtype(
                    b.dtype
                ):
                    problems.append(
                        f"{where}{p}: given {tuple(np.shape(a))} {np.dtype(a.dtype)}, model "
                        f"{tuple(np.shape(b))} {np.dtype(b.dtype)}"
                    )
            out[collection][name] = tree[name]
    if problems:
        raise ValueError(
            f"merge_pretrained: {len(problems)} problem(s):\n  " + "\n  ".join(problems)
        )
    return out


def load_sd_pretrained(
    fresh_variables: Mapping[str, Any],
    config: ModelConfig,
    layout: SDLayout,
    path: str | os.PathLike[str],
    *,
    unet_path: str | os.PathLike[str] | None = None,
    ignore_prefixes: Sequence[str] = (),
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Fresh variables with the VAE encoder and UNet from an SD-1.5 checkpoint.

    Returns (variables, torch extras): the extras hold the SD `post_quant_conv` when the file
    has it (kept for a complete official state dict on the way back).
    """
    sd = load_sd_state_dict(
        layout, path, config, unet_path=unet_path, ignore_prefixes=ignore_prefixes
    )
    partial = sd_partial_variables(sd, config, fresh_variables)
    extras = {k: v for k, v in sd.items() if k.startswith(sd_layouts.ONE2ANY_OPTIONAL_PREFIXES)}
    return merge_pretrained(fresh_variables, partial), extras
