"""ModelConfig: every width and hyperparameter of One2Any, plus presets and the official mapping.

Presets: `sd15()` (the official full size: SD-1.5 VAE encoder and UNet), `parity_tiny_a()` (the
torch parity fixture `tiny_a`), `tiny()` (smallest model the architecture allows with
GroupNorm(32), for CI training; 64 x 64 inputs work). `ModelConfig.from_official(d)` reads the
official hyperparameter names (`first_stage_config.ddconfig`, `unet_config.params`,
`text_adapter`, `ov9d_encoder`, `one2any`, `decoder`), as in a parity fixture's config.json.

Architectural constants of the official code that are not hyperparameters: the UNet returns
the outputs of output blocks [1, 4, 7, last] in reversed order (so it needs 4 levels and 2 res
blocks per level), the timestep is 1, the image side must be a multiple of 64.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import jax.numpy as jnp

from o2a_jax.config import ConfigError, from_dict
from o2a_jax.nn.kernel_policy import (
    CONV_IMPLS,
    ConvImpl,
    ConvPolicy,
    platform_of,
    resolve_conv_impl,
)

DTypeName = Literal["float32", "bfloat16", "float16"]


@dataclass(frozen=True)
class ModelConfig:
    """All One2Any hyperparameters (official names in comments)."""

    # SD VAE encoder (first_stage_config.ddconfig) and quant_conv (first_stage_config.embed_dim).
    vae_in_channels: int = 3
    vae_ch: int = 128
    vae_ch_mult: tuple[int, ...] = (1, 2, 4, 4)
    vae_num_res_blocks: int = 2
    vae_attn_resolutions: tuple[int, ...] = ()
    vae_resolution: int = 256  # only decides where attn_resolutions apply
    vae_z_channels: int = 4
    vae_double_z: bool = True
    vae_embed_dim: int = 4
    # ldm UNetModel (unet_config.params).
    unet_in_channels: int = 4
    unet_model_channels: int = 320
    unet_channel_mult: tuple[int, ...] = (1, 2, 4, 4)
    unet_num_res_blocks: int = 2
    unet_attention_resolutions: tuple[int, ...] = (4, 2, 1)
    unet_num_heads: int = 8
    unet_num_head_channels: int = -1
    unet_transformer_depth: int = 1
    unet_context_dim: int = 768
    unet_legacy: bool = False
    timestep: int = 1
    # Reference object encoder (official TextAdapterDepth).
    roe_in_channels: int = 7
    roe_hidden_channels: int = 128  # hard-coded 128 in the official code
    roe_text_dim: int = 768
    roe_pos_max_len: int = 400
    # OV9DEncoder fusion layers.
    fusion_ldm_prior: tuple[int, int, int] = (320, 640, 2560)
    fusion_out_dim: int = 1536
    fusion_groups: int = 16
    # Decoder and ROC head (One2Any embed_dim = decoder output channels).
    embed_dim: int = 192
    decoder_num_deconv: int = 3
    decoder_num_filters: tuple[int, ...] = (32, 32, 32)
    decoder_deconv_kernels: tuple[int, ...] = (2, 2, 2)
    # Query features (official `--dino` flag): "vae" = the SD VAE + UNet path only (official
    # default); "vae+dinov2" also runs a frozen DINOv2 ViT (o2a_jax.models.dinov2) on the query
    # RGB and concatenates its patch features, sampled on the fused map's 1/32 grid, after the
    # fused features: the decoder then reads fusion_out_dim + dinov2_embed_dim channels.
    query_features: Literal["vae", "vae+dinov2"] = "vae"
    # DINOv2 ViT; defaults are the official torch.hub 'dinov2_vitl14' (ViT-L/14).
    dinov2_embed_dim: int = 1024
    dinov2_depth: int = 24
    dinov2_num_heads: int = 16
    dinov2_mlp_ratio: int = 4
    dinov2_patch_size: int = 14
    dinov2_pos_grid: int = 37  # side of the position table: hub img_size 518 / patch 14
    # Numerics.
    dtype: DTypeName = "float32"  # operands of every conv / matmul / attention
    param_dtype: DTypeName = "float32"
    # Activations between layers (conv / norm outputs, residual sums). float32 (the official
    # numerics) or bfloat16 (half the memory traffic); norm statistics, the ROC head's last
    # conv, the output and the loss stay float32 either way.
    activation_dtype: DTypeName = "float32"
    remat: bool = False
    attention_impl: Literal["auto", "xla", "cudnn"] = "auto"
    # Convolution algorithms (o2a_jax.nn.kernel_policy): "auto" = "cpu_tuned" on the cpu
    # backend, "xla" (the vendor convolution) on every accelerator.
    conv_impl: ConvImpl = "auto"
    # Mapped axis over which training-mode BatchNorm pools its batch statistics (None: each
    # device uses its own batch, as the official DDP training without SyncBatchNorm did).
    bn_axis_name: str | None = None

    def __post_init__(self) -> None:
        self.validate()

    # ----------------------------------------------------------------- derived quantities
    @property
    def unet_level_channels(self) -> tuple[int, ...]:
        return tuple(self.unet_model_channels * m for m in self.unet_channel_mult)

    @property
    def unet_time_embed_dim(self) -> int:
        return 4 * self.unet_model_channels

    def unet_heads(self, channels: int) -> tuple[int, int]:
        """(num_heads, dim_head) of a SpatialTransformer at `channels` (ldm rule)."""
        if self.unet_num_head_channels == -1:
            heads, dim_head = self.unet_num_heads, channels // self.unet_num_heads
        else:
            heads = channels // self.unet_num_head_channels
            dim_head = self.unet_num_head_channels
        if self.unet_legacy:
            dim_head = channels // heads
        return heads, dim_head

    @property
    def uses_dinov2(self) -> bool:
        return self.query_features == "vae+dinov2"

    @property
    def vae_latent_channels(self) -> int:
        return 2 * self.vae_z_channels if self.vae_double_z else self.vae_z_channels

    @property
    def compute_dtype(self) -> Any:
        return jnp.dtype(self.dtype)

    @property
    def storage_dtype(self) -> Any:
        return jnp.dtype(self.param_dtype)

    @property
    def activations(self) -> Any:
        return jnp.dtype(self.activation_dtype)

    @property
    def attention_implementation(self) -> str | None:
        return None if self.attention_impl == "auto" else self.attention_impl

    @property
    def conv_policy(self) -> ConvPolicy:
        """The `ConvPolicy` of `conv_impl` (default CPU thresholds)."""
        return ConvPolicy(self.conv_impl)

    def for_devices(self, devices: Iterable[Any]) -> ModelConfig:
        """This config with `conv_impl` "auto" resolved for the platform of `devices` (a mesh's
        or a TPU topology's devices): what a model compiled for them must run."""
        return self.replace(conv_impl=resolve_conv_impl(self.conv_impl, platform_of(devices)))

    # ----------------------------------------------------------------- validation
    def validate(self) -> None:
        """Raise ConfigError when the widths cannot form the official wiring."""
        errors = []
        c = self.unet_level_channels
        if len(self.unet_channel_mult) != 4 or self.unet_num_res_blocks != 2:
            errors.append(
                "unet_channel_mult must have 4 levels and unet_num_res_blocks must be 2 "
                "(the official hierarchical outputs are output blocks 1, 4, 7 and 11)"
            )
        elif tuple(self.fusion_ldm_prior) != (c[0], c[1], c[2] + c[3]):
            errors.append(
                f"fusion_ldm_prior {self.fusion_ldm_prior} must be {(c[0], c[1], c[2] + c[3])} "
                "(UNet output widths)"
            )
        if len(self.vae_ch_mult) != 4:
            errors.append("vae_ch_mult must have 4 levels (latent at 1/8 of the image)")
        if self.vae_embed_dim != self.unet_in_channels:
            errors.append(
                f"vae_embed_dim {self.vae_embed_dim} != unet_in_channels {self.unet_in_channels}"
            )
        if self.roe_text_dim != self.unet_context_dim:
            errors.append(
                f"roe_text_dim {self.roe_text_dim} != unet_context_dim {self.unet_context_dim}"
            )
        for ch in (self.vae_ch * m for m in self.vae_ch_mult):
            if ch % 32:
                errors.append(f"VAE width {ch} is not a multiple of 32 (GroupNorm(32))")
        for ch in c:
            if ch % 32:
                errors.append(f"UNet width {ch} is not a multiple of 32 (GroupNorm(32))")
            heads, dim_head = self.unet_heads(ch)
            if heads * dim_head != ch:
                errors.append(f"UNet width {ch} does not split into {heads} heads")
        for ch in (c[0], c[1], self.fusion_out_dim):
            if ch % self.fusion_groups:
                errors.append(f"fusion width {ch} not divisible by {self.fusion_groups} groups")
        n = self.decoder_num_deconv
        if len(self.decoder_num_filters) != n or len(self.decoder_deconv_kernels) != n:
            errors.append(
                "decoder_num_filters / decoder_deconv_kernels need decoder_num_deconv items"
            )
        if n != 3:
            errors.append("decoder_num_deconv must be 3 (x8 deconv then x4 bilinear = full size)")
        for k in self.decoder_deconv_kernels:
            if k not in (2, 3, 4):
                errors.append(f"deconv kernel {k} not in (2, 3, 4) (official _get_deconv_cfg)")
        if self.roe_text_dim % 2:
            errors.append("roe_text_dim must be even (sinusoidal positional table)")
        if self.timestep < 0:
            errors.append("timestep must be >= 0")
        if self.conv_impl not in CONV_IMPLS:
            errors.append(f"conv_impl {self.conv_impl!r} not in {CONV_IMPLS}")
        errors += self._dinov2_errors()
        if errors:
            raise ConfigError("invalid ModelConfig: " + "; ".join(errors))

    def _dinov2_errors(self) -> list[str]:
        if self.query_features not in ("vae", "vae+dinov2"):
            return [f"query_features {self.query_features!r} not in ('vae', 'vae+dinov2')"]
        errors = []
        for name in ("embed_dim", "depth", "num_heads", "mlp_ratio", "patch_size", "pos_grid"):
            if getattr(self, f"dinov2_{name}") < 1:
                errors.append(f"dinov2_{name} must be >= 1")
        if self.dinov2_num_heads > 0 and self.dinov2_embed_dim % self.dinov2_num_heads:
            errors.append(
                f"dinov2_embed_dim {self.dinov2_embed_dim} does not split into "
                f"{self.dinov2_num_heads} heads"
            )
        return errors

    def replace(self, **changes: Any) -> ModelConfig:
        return dataclasses.replace(self, **changes)

    # ----------------------------------------------------------------- official names
    @classmethod
    def from_official(cls, config: dict[str, Any], **overrides: Any) -> ModelConfig:
        """Build from official hyperparameter names (a fixture config.json, or the same keys
        under `model.params` as in ldm yaml files; `OFFICIAL_NAMES`). Missing sections keep
        the sd15 defaults."""
        if "model" in config and "params" in config["model"]:
            config = {**config, **config["model"]["params"]}
        sections = _official_sections(config)
        out: dict[str, Any] = {
            name: sections[section][key]
            for section, names in OFFICIAL_NAMES.items()
            for key, name in names.items()
            if key in sections[section]
        }
        if config.get("dino"):  # the official --dino flag
            out["query_features"] = "vae+dinov2"
        out.update(overrides)
        return from_dict(cls, out)


def _official_sections(config: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The sections of an official config that `OFFICIAL_NAMES` reads ({} when missing)."""
    first = config.get("first_stage_config", {})
    first = first.get("params", first)
    unet = config.get("unet_config", {})
    adapter = config.get("text_adapter", {})
    return {
        "first_stage_config": first,
        "first_stage_config.ddconfig": first.get("ddconfig", {}),
        "unet_config": unet,
        "unet_config.params": unet.get("params", {}),
        "text_adapter": adapter,
        "text_adapter.pos_embed": adapter.get("pos_embed", {}),
        **{name: config.get(name, {}) for name in ("ov9d_encoder", "one2any", "decoder")},
    }


_UNET_NAMES = (
    "in_channels", "model_channels", "channel_mult", "num_res_blocks", "attention_resolutions",
    "num_heads", "num_head_channels", "transformer_depth", "context_dim", "legacy",
)  # fmt: skip
OFFICIAL_NAMES: dict[str, dict[str, str]] = {
    "first_stage_config.ddconfig": {
        "in_channels": "vae_in_channels",
        "ch": "vae_ch",
        "ch_mult": "vae_ch_mult",
        "num_res_blocks": "vae_num_res_blocks",
        "attn_resolutions": "vae_attn_resolutions",
        "resolution": "vae_resolution",
        "z_channels": "vae_z_channels",
        "double_z": "vae_double_z",
    },
    "first_stage_config": {"embed_dim": "vae_embed_dim"},
    "unet_config.params": {name: "unet_" + name for name in _UNET_NAMES},
    "unet_config": {"timestep": "timestep"},
    "text_adapter": {
        "c_in": "roe_in_channels",
        "hidden_channels": "roe_hidden_channels",
        "text_dim": "roe_text_dim",
    },
    "text_adapter.pos_embed": {"max_len": "roe_pos_max_len"},
    "ov9d_encoder": {
        "ldm_prior": "fusion_ldm_prior",
        "out_dim": "fusion_out_dim",
        "groupnorm_groups": "fusion_groups",
    },
    "one2any": {"embed_dim": "embed_dim"},
    "decoder": {
        "num_deconv": "decoder_num_deconv",
        "num_filters": "decoder_num_filters",
        "deconv_kernels": "decoder_deconv_kernels",
    },
}
"""{official section (dotted: nested): {official key: ModelConfig field}} (`from_official`)."""


def sd15(**overrides: Any) -> ModelConfig:
    """The official full-size One2Any (SD-1.5 VAE encoder + UNet, 916.9 M parameters)."""
    return ModelConfig().replace(**overrides)


def parity_tiny_a(**overrides: Any) -> ModelConfig:
    """The torch parity fixture `tiny_a` (11.2 M parameters)."""
    return ModelConfig(
        vae_ch=32,
        unet_model_channels=32,
        unet_num_heads=4,
        unet_context_dim=64,
        roe_text_dim=64,
        fusion_ldm_prior=(32, 64, 256),
        fusion_out_dim=128,
        embed_dim=16,
    ).replace(**overrides)


def tiny(**overrides: Any) -> ModelConfig:
    """Smallest official-wiring model (GroupNorm(32) needs widths of 32): for CI training."""
    return ModelConfig(
        vae_ch=32,
        vae_ch_mult=(1, 1, 1, 1),
        vae_num_res_blocks=1,
        unet_model_channels=32,
        unet_channel_mult=(1, 1, 1, 1),
        unet_attention_resolutions=(4, 2, 1),
        unet_num_heads=2,
        unet_context_dim=32,
        roe_hidden_channels=32,
        roe_text_dim=32,
        fusion_ldm_prior=(32, 32, 64),
        fusion_out_dim=32,
        embed_dim=16,
        decoder_num_filters=(16, 16, 16),
    ).replace(**overrides)


PRESETS = {"sd15": sd15, "parity_tiny_a": parity_tiny_a, "tiny": tiny}


def preset(name: str) -> ModelConfig:
    """Preset by name ("sd15", "parity_tiny_a", "tiny")."""
    if name not in PRESETS:
        raise ConfigError(f"unknown model preset {name!r}; known: {sorted(PRESETS)}")
    return PRESETS[name]()


def load_model_config(spec: str) -> ModelConfig:
    """A preset name (`PRESETS`) or the path of an official-style config.json (the official
    `first_stage_config` / `unet_config` layout, `ModelConfig.from_official`)."""
    if spec in PRESETS:
        return preset(spec)
    path = Path(spec)
    if not path.is_file():
        raise ValueError(f"--config: {spec!r} is neither a preset {sorted(PRESETS)} nor a file")
    return ModelConfig.from_official(json.loads(path.read_text()))
