"""Starting weights for a training run (`train.py --init-from PATH`), through the converter.

`PATH` may be any of:

* a converted checkpoint directory (`python -m o2a_jax.convert --from ...`): every variable is
  taken from it, strictly (names, shapes, dtypes);
* an official One2Any state-dict file (`.ckpt` / `.pth` / `.pt` holding a `model` dict, or
  `.safetensors` / `.npz`; a `module.` prefix is stripped): every variable, strictly;
* an original Stable-Diffusion-1.5 file in the CompVis layout (keys `first_stage_model.*`,
  `model.diffusion_model.*`): the VAE encoder and the UNet; the reference encoder, fusion,
  decoder and ROC head keep their fresh initialisation;
* a diffusers SD-1.5 directory (`vae/diffusion_pytorch_model.safetensors` and
  `unet/diffusion_pytorch_model.safetensors`): as the CompVis file.

A state-dict file is a CompVis SD checkpoint when any of its keys starts with one of
`COMPVIS_MARKERS`, else an official One2Any one. Nothing is ever silently re-initialised: an
unknown, missing or mis-shaped entry raises one error that lists them.

A `query_features="vae+dinov2"` model takes a converted checkpoint (made with `--input-dinov2`)
or an official One2Any checkpoint trained with `--dino`; an SD source or a DINOv2 hub file
alone is refused (it would leave the frozen ViT, or everything else, at its initialisation).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from o2a_jax.convert import checkpoint, dinov2, formats, pipeline, sd_layouts
from o2a_jax.models.config import ModelConfig

COMPVIS_MARKERS: tuple[str, ...] = ("first_stage_model.", "model.diffusion_model.")
DIFFUSERS_VAE = Path("vae") / "diffusion_pytorch_model.safetensors"
DIFFUSERS_UNET = Path("unet") / "diffusion_pytorch_model.safetensors"


def _host(variables: Mapping[str, Any]) -> dict[str, Any]:
    return {c: jax.tree.map(np.asarray, dict(tree)) for c, tree in variables.items()}


def _shape_tree(variables: Mapping[str, Any]) -> dict[str, Any]:
    return {
        c: jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), dict(tree))
        for c, tree in variables.items()
        if tree or c == "params"
    }


def load_init_weights(
    path: str | os.PathLike[str], config: ModelConfig, fresh_variables: Mapping[str, Any]
) -> tuple[dict[str, Any], str]:
    """Variables for a run that starts from `path` (see the module docstring for the kinds).

    Args:
      path: converted checkpoint directory, diffusers directory, or state-dict file.
      config: the run's model config (decides the expected names and shapes).
      fresh_variables: {"params", "batch_stats"} of a freshly initialised model (arrays); the
        parts an SD checkpoint does not hold keep these values.
    Returns:
      (variables as host numpy arrays with exactly the tree of `fresh_variables`, a one-line
      description of what was loaded, for the log).
    Raises:
      FileNotFoundError: `path` does not exist, or is a directory of neither kind.
      ValueError / ConversionError / LayoutError: the weights do not fit the model (all
        offenders listed).
    """
    path = Path(path)
    fresh = _host(fresh_variables)
    if path.is_dir():
        if checkpoint.is_converted(path):
            loaded = checkpoint.load_converted(path, _shape_tree(fresh)).variables
            return {**fresh, **_host(loaded)}, f"converted checkpoint {path}"
        vae, unet = path / DIFFUSERS_VAE, path / DIFFUSERS_UNET
        if vae.is_file() and unet.is_file():
            dinov2.check_needs(config, None, f"--init-from {path} (an SD-1.5 folder)")
            variables, _ = pipeline.load_sd_pretrained(
                fresh, config, "diffusers", vae, unet_path=unet
            )
            return _host(variables), f"diffusers SD-1.5 VAE encoder + UNet from {path}"
        raise FileNotFoundError(
            f"--init-from: {path} is a directory but neither a converted checkpoint "
            f"({checkpoint.VARIABLES_ITEM}/ and {checkpoint.CONFIG_ITEM}/ inside) nor a "
            f"diffusers folder ({DIFFUSERS_VAE} and {DIFFUSERS_UNET} inside)"
        )
    if not path.exists():
        raise FileNotFoundError(f"--init-from: no file or directory at {path}")
    state_dict = formats.load_state_dict(path, to_float32=True)
    if dinov2.is_hub_state_dict(state_dict):
        raise ValueError(
            f"--init-from: {path} holds DINOv2 hub weights alone; convert them with the SD-1.5 "
            "weights first (python -m o2a_jax.convert --from compvis ... --input-dinov2 PATH)"
        )
    if any(k.startswith(COMPVIS_MARKERS) for k in state_dict):
        dinov2.check_needs(config, None, f"--init-from {path} (an SD-1.5 file)")
        sd = sd_layouts.compvis_to_one2any(state_dict)
        partial = pipeline.sd_partial_variables(sd, config, fresh)
        variables = pipeline.merge_pretrained(fresh, partial)
        return _host(variables), f"CompVis SD-1.5 VAE encoder + UNet from {path}"
    variables, _ = pipeline.official_to_variables(state_dict, config)
    return {**fresh, **_host(variables)}, f"official One2Any weights from {path}"
