"""The SD (ldm AutoencoderKL) encoder + quant_conv: RGB in [-1, 1] -> latent mean.

Module tree mirrors ldm's `Encoder` (conv_in, down_{i}/block_{j}, down_{i}/attn_{j},
down_{i}/downsample/conv, mid/block_1, mid/attn_1, mid/block_2, norm_out, conv_out) and
AutoencoderKL's `quant_conv`. Every GroupNorm is GroupNorm(32, eps=1e-6); downsampling pads
(0, 1, 0, 1) (right and bottom only) before a 3x3 stride-2 conv without padding.
"""

from __future__ import annotations

import flax.linen as nn
import jax

from o2a_jax.models.config import ModelConfig
from o2a_jax.nn.attention import multi_head_attention
from o2a_jax.nn.layers import ConvPolicyModule

_EPS = 1e-6


class VAEResnetBlock(ConvPolicyModule):
    """ldm ResnetBlock without time embedding: x + conv2(swish(norm2(conv1(swish(norm1(x))))))."""

    out_channels: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        L = self.layers
        h = nn.swish(L.group_norm(32, _EPS, name="norm1")(x))
        h = L.conv(self.out_channels, 3, padding=1, name="conv1")(h)
        h = nn.swish(L.group_norm(32, _EPS, name="norm2")(h))
        h = L.conv(self.out_channels, 3, padding=1, name="conv2")(h)
        if x.shape[-1] != self.out_channels:
            x = L.conv(self.out_channels, 1, name="nin_shortcut")(x)
        return x + h


class VAEAttnBlock(ConvPolicyModule):
    """ldm AttnBlock: single-head self-attention over H*W with 1x1-conv q, k, v, proj_out."""

    attention_impl: str | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        L = self.layers
        b, h, w, c = x.shape
        y = L.group_norm(32, _EPS, name="norm")(x)
        q, k, v = (
            L.conv(c, 1, name=n)(y).reshape(b, h * w, c).astype(self.dtype) for n in ("q", "k", "v")
        )
        a = multi_head_attention(q, k, v, 1, implementation=self.attention_impl)
        # the attention output re-enters the activation dtype (x's) before its projection
        return x + L.conv(c, 1, name="proj_out")(a.reshape(b, h, w, c).astype(x.dtype))


class VAEDownsample(ConvPolicyModule):
    """Zero pad right/bottom by 1, then 3x3 stride-2 conv (padding 0): H -> H // 2."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return self.layers.conv(x.shape[-1], 3, stride=2, padding=((0, 1), (0, 1)), name="conv")(x)


class VAEDownLevel(ConvPolicyModule):
    """One resolution level of the encoder: res blocks (+ attention), optional downsample."""

    out_channels: int
    num_res_blocks: int
    with_attn: bool
    with_downsample: bool
    attention_impl: str | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        conv = self.layers.numerics
        for j in range(self.num_res_blocks):
            x = VAEResnetBlock(self.out_channels, name=f"block_{j}", **conv)(x)
            if self.with_attn:
                x = VAEAttnBlock(attention_impl=self.attention_impl, name=f"attn_{j}", **conv)(x)
        if self.with_downsample:
            x = VAEDownsample(name="downsample", **conv)(x)
        return x


class VAEMid(ConvPolicyModule):
    """Middle: block_1, attn_1, block_2 (torch attribute names, kept verbatim)."""

    attention_impl: str | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        conv = self.layers.numerics
        c = x.shape[-1]
        x = VAEResnetBlock(c, name="block_1", **conv)(x)
        x = VAEAttnBlock(attention_impl=self.attention_impl, name="attn_1", **conv)(x)
        return VAEResnetBlock(c, name="block_2", **conv)(x)


class VAEEncoderNet(ConvPolicyModule):
    """ldm Encoder: (B, H, W, 3) in [-1, 1] -> (B, H/8, W/8, 2 * z_channels) (double_z)."""

    config: ModelConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg, L = self.config, self.layers
        impl = cfg.attention_implementation
        h = L.conv(cfg.vae_ch, 3, padding=1, name="conv_in")(x)
        res = cfg.vae_resolution
        last = len(cfg.vae_ch_mult) - 1
        for i, mult in enumerate(cfg.vae_ch_mult):
            h = VAEDownLevel(
                cfg.vae_ch * mult,
                cfg.vae_num_res_blocks,
                with_attn=res in cfg.vae_attn_resolutions,
                with_downsample=i != last,
                attention_impl=impl,
                name=f"down_{i}",
                **L.numerics,
            )(h)
            if i != last:
                res //= 2
        h = VAEMid(attention_impl=impl, name="mid", **L.numerics)(h)
        h = nn.swish(L.group_norm(32, _EPS, name="norm_out")(h))
        return L.conv(cfg.vae_latent_channels, 3, padding=1, name="conv_out")(h)


class VAEEncoder(ConvPolicyModule):
    """AutoencoderKL.encode(x).mode(): (B, H, W, 3) in [-1, 1] -> (B, H/8, W/8, embed_dim).

    The latent is the mean half of quant_conv's moments; no SD scale factor is applied.
    """

    config: ModelConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg, L = self.config, self.layers
        h = VAEEncoderNet(cfg, name="encoder", **L.numerics)(x)
        moments_channels = 2 * cfg.vae_embed_dim if cfg.vae_double_z else cfg.vae_embed_dim
        moments = L.conv(moments_channels, 1, name="quant_conv")(h)
        return moments[..., : cfg.vae_embed_dim]
