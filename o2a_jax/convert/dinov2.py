"""DINOv2 hub weights -> the `dino` subtree of a `query_features="vae+dinov2"` model.

The user supplies the file the official code's `torch.hub.load('facebookresearch/dinov2',
'dinov2_vitl14')` downloads, `dinov2_vitl14_pretrain.pth` (a bare state dict; `.pth` needs the
torch extra), or the same tensors as `.safetensors` / `.npz`. Its keys are the hub model's
(`cls_token`, `pos_embed`, `mask_token`, `patch_embed.proj.*`, `blocks.{i}.{norm1, attn.qkv,
attn.proj, ls1.gamma, norm2, mlp.fc1, mlp.fc2, ls2.gamma}.*`, `norm.*`); in an official One2Any
checkpoint the same tensors sit under `dino.` (its attribute `self.dino`), so the One2Any key
rules (`keys.PREFIX_RULES`, `torch_layout.LEAF_RULES`) convert them once prefixed. Strict: the
file must hold exactly the model's DINOv2 tensors with its shapes (`model.dinov2_*`; the
unused `mask_token` may be present); otherwise one `LayoutError` names every offending entry
(in One2Any naming, `dino.<hub key>`).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from o2a_jax.convert import formats, keys, pipeline
from o2a_jax.models.config import ModelConfig

PREFIX = "dino."
TOP_LEVEL = ("dino",)
HUB_FILE = "dinov2_vitl14_pretrain.pth"
HUB_MARKERS = ("cls_token", "patch_embed.proj.weight")  # a file holding both is a hub file


def is_hub_state_dict(state_dict: Mapping[str, Any]) -> bool:
    """True for a DINOv2 hub state dict (unprefixed `HUB_MARKERS` keys)."""
    return all(k in state_dict for k in HUB_MARKERS)


def check_needs(config: ModelConfig, path: str | os.PathLike[str] | None, flag: str) -> None:
    """Raise ValueError when DINOv2 weights are given for a model without DINOv2, or missing
    for one with it (its frozen ViT would stay random); `flag` names the option."""
    if path is not None and not config.uses_dinov2:
        raise ValueError(f"{flag}: model.query_features is {config.query_features!r} (no DINOv2)")
    if path is None and config.uses_dinov2:
        raise ValueError(
            f"{flag}: model.query_features 'vae+dinov2' needs the DINOv2 weights ({HUB_FILE} "
            "for the official ViT-L/14); the frozen ViT is never left random"
        )


def dinov2_partial_variables(
    hub_state_dict: Mapping[str, np.ndarray],
    config: ModelConfig,
    fresh_variables: Mapping[str, Any],
) -> dict[str, Any]:
    """{"params": {"dino": ...}, ...} from a hub state dict (LayoutError on any mismatch)."""
    given = {
        PREFIX + k: v for k, v in hub_state_dict.items() if keys.ignore_reason(PREFIX + k) is None
    }
    return pipeline.partial_variables(
        given,
        config,
        fresh_variables,
        (PREFIX,),
        TOP_LEVEL,
        what=f"DINOv2 weights vs model.dinov2_* (keys shown under {PREFIX!r})",
    )


def load_dinov2_pretrained(
    fresh_variables: Mapping[str, Any], config: ModelConfig, path: str | os.PathLike[str]
) -> dict[str, Any]:
    """`fresh_variables` with the `dino` subtree read from the hub weight file at `path`;
    every other subtree is the very object of `fresh_variables`."""
    hub = formats.load_state_dict(path, to_float32=True)
    partial = dinov2_partial_variables(hub, config, fresh_variables)
    return pipeline.merge_pretrained(fresh_variables, partial, TOP_LEVEL)
