"""The SD (ldm AutoencoderKL) encoder + quant_conv: RGB in [-1, 1] -> latent mean.

Module tree mirrors ldm's `Encoder` (conv_in, down_{i}/block_{j}, down_{i}/attn_{j},
down_{i}/downsample/conv, mid/block_1, mid/attn_1, mid/block_2, norm_out, conv_out) and
AutoencoderKL's `quant_conv`. Every GroupNorm is GroupNorm(32, eps=1e-6); downsampling pads
(0, 1, 0, 1) (right and bottom only) before a 3x3 stride-2 conv without padding.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from o2a_jax.models.config import ModelConfig
from o2a_jax.nn.attention import multi_head_attention
from o2a_jax.nn.conv import Conv2d
from o2a_jax.nn.kernel_policy import ConvPolicy
from o2a_jax.nn.norm import GroupNorm

_EPS = 1e-6


class VAEResnetBlock(nn.Module):
    """ldm ResnetBlock without time embedding: x + conv2(swish(norm2(conv1(swish(norm1(x))))))."""

    out_channels: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    conv_policy: ConvPolicy = ConvPolicy()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        conv = dict(kw, conv_policy=self.conv_policy)
        h = nn.swish(GroupNorm(32, _EPS, name="norm1", param_dtype=self.param_dtype)(x))
        h = Conv2d(self.out_channels, 3, padding=1, name="conv1", **conv)(h)
        h = nn.swish(GroupNorm(32, _EPS, name="norm2", param_dtype=self.param_dtype)(h))
        h = Conv2d(self.out_channels, 3, padding=1, name="conv2", **conv)(h)
        if x.shape[-1] != self.out_channels:
            x = Conv2d(self.out_channels, 1, name="nin_shortcut", **conv)(x)
        return x + h


class VAEAttnBlock(nn.Module):
    """ldm AttnBlock: single-head self-attention over H*W with 1x1-conv q, k, v, proj_out."""

    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    conv_policy: ConvPolicy = ConvPolicy()
    attention_impl: str | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        conv = dict(kw, conv_policy=self.conv_policy)
        b, h, w, c = x.shape
        y = GroupNorm(32, _EPS, name="norm", param_dtype=self.param_dtype)(x)
        q, k, v = (
            Conv2d(c, 1, name=n, **conv)(y).reshape(b, h * w, c).astype(self.dtype)
            for n in ("q", "k", "v")
        )
        a = multi_head_attention(q, k, v, 1, implementation=self.attention_impl)
        # the attention output re-enters the activation dtype (x's) before its projection
        return x + Conv2d(c, 1, name="proj_out", **conv)(a.reshape(b, h, w, c).astype(x.dtype))


class VAEDownsample(nn.Module):
    """Zero pad right/bottom by 1, then 3x3 stride-2 conv (padding 0): H -> H // 2."""

    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    conv_policy: ConvPolicy = ConvPolicy()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return Conv2d(
            x.shape[-1],
            3,
            stride=2,
            padding=((0, 1), (0, 1)),
            dtype=self.dtype,
            conv_policy=self.conv_policy,
            param_dtype=self.param_dtype,
            name="conv",
        )(x)


class VAEDownLevel(nn.Module):
    """One resolution level of the encoder: res blocks (+ attention), optional downsample."""

    out_channels: int
    num_res_blocks: int
    with_attn: bool
    with_downsample: bool
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    conv_policy: ConvPolicy = ConvPolicy()
    attention_impl: str | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        conv = dict(kw, conv_policy=self.conv_policy)
        for j in range(self.num_res_blocks):
            x = VAEResnetBlock(self.out_channels, name=f"block_{j}", **conv)(x)
            if self.with_attn:
                x = VAEAttnBlock(attention_impl=self.attention_impl, name=f"attn_{j}", **conv)(x)
        if self.with_downsample:
            x = VAEDownsample(name="downsample", **conv)(x)
        return x


class VAEMid(nn.Module):
    """Middle: block_1, attn_1, block_2 (torch attribute names, kept verbatim)."""

    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    conv_policy: ConvPolicy = ConvPolicy()
    attention_impl: str | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        conv = dict(kw, conv_policy=self.conv_policy)
        c = x.shape[-1]
        x = VAEResnetBlock(c, name="block_1", **conv)(x)
        x = VAEAttnBlock(attention_impl=self.attention_impl, name="attn_1", **conv)(x)
        return VAEResnetBlock(c, name="block_2", **conv)(x)


class VAEEncoderNet(nn.Module):
    """ldm Encoder: (B, H, W, 3) in [-1, 1] -> (B, H/8, W/8, 2 * z_channels) (double_z)."""

    config: ModelConfig
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    conv_policy: ConvPolicy = ConvPolicy()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.config
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        conv = dict(kw, conv_policy=self.conv_policy)
        impl = cfg.attention_implementation
        h = Conv2d(cfg.vae_ch, 3, padding=1, name="conv_in", **conv)(x)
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
                **conv,
            )(h)
            if i != last:
                res //= 2
        h = VAEMid(attention_impl=impl, name="mid", **conv)(h)
        h = nn.swish(GroupNorm(32, _EPS, name="norm_out", param_dtype=self.param_dtype)(h))
        return Conv2d(cfg.vae_latent_channels, 3, padding=1, name="conv_out", **conv)(h)


class VAEEncoder(nn.Module):
    """AutoencoderKL.encode(x).mode(): (B, H, W, 3) in [-1, 1] -> (B, H/8, W/8, embed_dim).

    The latent is the mean half of quant_conv's moments; no SD scale factor is applied.
    """

    config: ModelConfig
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    conv_policy: ConvPolicy = ConvPolicy()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.config
        h = VAEEncoderNet(cfg, self.dtype, self.param_dtype, self.conv_policy, name="encoder")(x)
        moments_channels = 2 * cfg.vae_embed_dim if cfg.vae_double_z else cfg.vae_embed_dim
        moments = Conv2d(
            moments_channels,
            1,
            dtype=self.dtype,
            conv_policy=self.conv_policy,
            param_dtype=self.param_dtype,
            name="quant_conv",
        )(h)
        return moments[..., : cfg.vae_embed_dim]
