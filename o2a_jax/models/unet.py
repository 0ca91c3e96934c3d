"""The ldm UNetModel (SD-1.5 layout, without `out`) with One2Any's hierarchical outputs.

Module names mirror ldm's: time_embed_{0,2}, input_blocks_{i}_{j}, middle_block_{j},
output_blocks_{i}_{j} (the TimestepEmbedSequential children are flattened into `_{j}`), ResBlock
in_layers_{0,2} / emb_layers_1 / out_layers_{0,3} / skip_connection, SpatialTransformer norm /
proj_in / transformer_blocks_{k} / proj_out, BasicTransformerBlock attn1 / ff / attn2 /
norm1..3, CrossAttention to_q / to_k / to_v / to_out_0, FeedForward net_0/proj / net_2.

Numerics as ldm: ResBlock GroupNorm32 (32 groups, eps 1e-5, float32), SpatialTransformer
GroupNorm eps 1e-6, LayerNorm eps 1e-5, SiLU, GEGLU feed-forward (mult 4), attention scale
dim_head^-0.5; downsample = 3x3 stride-2 conv with padding 1; upsample = nearest x2 + conv3x3.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from o2a_jax.models.config import ModelConfig
from o2a_jax.nn.attention import geglu, multi_head_attention
from o2a_jax.nn.embedding import timestep_embedding
from o2a_jax.nn.layers import ConvPolicyModule, DtypeModule
from o2a_jax.nn.resize import upsample_nearest

# Output blocks whose outputs One2Any's register_hier_output collects (plus the last one).
HIER_OUTPUT_BLOCKS = (1, 4, 7)


class ResBlock(ConvPolicyModule):
    """ldm ResBlock (use_scale_shift_norm=False, dropout 0): (B,H,W,C), emb (B,E) -> (B,H,W,out)."""

    out_channels: int

    @nn.compact
    def __call__(self, x: jax.Array, emb: jax.Array) -> jax.Array:
        L = self.layers
        h = nn.silu(L.group_norm(32, 1e-5, name="in_layers_0")(x))
        h = L.conv(self.out_channels, 3, padding=1, name="in_layers_2")(h)
        e = L.linear(self.out_channels, name="emb_layers_1")(nn.silu(emb))
        h = h + e[:, None, None, :].astype(h.dtype)
        h = nn.silu(L.group_norm(32, 1e-5, name="out_layers_0")(h))
        h = L.conv(self.out_channels, 3, padding=1, name="out_layers_3")(h)
        if x.shape[-1] != self.out_channels:
            x = L.conv(self.out_channels, 1, name="skip_connection")(x)
        return x + h


class CrossAttention(DtypeModule):
    """ldm CrossAttention: q from x (B,T,C), k/v from context (B,S,Cc); no q/k/v bias."""

    num_heads: int
    dim_head: int
    attention_impl: str | None = None

    @nn.compact
    def __call__(self, x: jax.Array, context: jax.Array | None = None) -> jax.Array:
        L = self.layers
        inner = self.num_heads * self.dim_head
        context = x if context is None else context
        q = L.linear(inner, use_bias=False, name="to_q")(x)
        k = L.linear(inner, use_bias=False, name="to_k")(context)
        v = L.linear(inner, use_bias=False, name="to_v")(context)
        q, k, v = (t.astype(self.dtype) for t in (q, k, v))
        a = multi_head_attention(q, k, v, self.num_heads, implementation=self.attention_impl)
        # the attention output re-enters the activation dtype (x's) before its projection
        return L.linear(x.shape[-1], name="to_out_0")(a.astype(x.dtype))


class GEGLU(DtypeModule):
    """proj to 2 * inner, split [value, gate], value * gelu(gate)."""

    inner: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return geglu(self.layers.linear(2 * self.inner, name="proj")(x))


class FeedForward(DtypeModule):
    """ldm FeedForward(glu=True, mult=4): net_0 = GEGLU, net_2 = Linear(inner, dim)."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        L = self.layers
        dim = x.shape[-1]
        h = GEGLU(4 * dim, name="net_0", **L.dtypes)(x)
        return L.linear(dim, name="net_2")(h)


class BasicTransformerBlock(DtypeModule):
    """x += attn1(norm1(x)); x += attn2(norm2(x), context); x += ff(norm3(x))."""

    num_heads: int
    dim_head: int
    attention_impl: str | None = None

    @nn.compact
    def __call__(self, x: jax.Array, context: jax.Array) -> jax.Array:
        L = self.layers
        attn = dict(attention_impl=self.attention_impl, **L.dtypes)
        x = x + CrossAttention(self.num_heads, self.dim_head, name="attn1", **attn)(
            L.layer_norm(1e-5, name="norm1")(x)
        )
        x = x + CrossAttention(self.num_heads, self.dim_head, name="attn2", **attn)(
            L.layer_norm(1e-5, name="norm2")(x), context
        )
        return x + FeedForward(name="ff", **L.dtypes)(L.layer_norm(1e-5, name="norm3")(x))


class SpatialTransformer(ConvPolicyModule):
    """ldm SpatialTransformer (conv proj_in/proj_out): (B,H,W,C), context (B,S,Cc) -> (B,H,W,C)."""

    num_heads: int
    dim_head: int
    depth: int = 1
    attention_impl: str | None = None

    @nn.compact
    def __call__(self, x: jax.Array, context: jax.Array) -> jax.Array:
        L = self.layers
        b, h, w, c = x.shape
        inner = self.num_heads * self.dim_head
        y = L.group_norm(32, 1e-6, name="norm")(x)
        y = L.conv(inner, 1, name="proj_in")(y).reshape(b, h * w, inner)
        for k in range(self.depth):
            y = BasicTransformerBlock(
                self.num_heads,
                self.dim_head,
                attention_impl=self.attention_impl,
                name=f"transformer_blocks_{k}",
                **L.dtypes,
            )(y, context)
        y = L.conv(c, 1, name="proj_out")(y.reshape(b, h, w, inner))
        return y + x


class Downsample(ConvPolicyModule):
    """3x3 stride-2 conv with padding 1 (torch child `op`): H -> ceil(H / 2)."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return self.layers.conv(x.shape[-1], 3, stride=2, padding=1, name="op")(x)


class Upsample(ConvPolicyModule):
    """Nearest x2, then 3x3 conv with padding 1 (torch child `conv`)."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return self.layers.conv(x.shape[-1], 3, padding=1, name="conv")(upsample_nearest(x, 2))


class UNet(ConvPolicyModule):
    """UNet with register_hier_output: latents (B,h,w,4), context (B,N,C) -> 4 feature maps.

    Returns [out(block 11), out(block 7), out(block 4), out(block 1)] (the UNetWrapper's reversed
    order), at resolutions h, h/2, h/4, h/8 with widths c0, c1, c2, c3 of `unet_level_channels`.
    The timestep is `config.timestep` for every sample. `config.remat` rematerialises every
    ResBlock and SpatialTransformer (same numbers, less activation memory).
    """

    config: ModelConfig

    @nn.compact
    def __call__(self, x: jax.Array, context: jax.Array) -> list[jax.Array]:
        cfg, L = self.config, self.layers
        conv = L.numerics
        impl = cfg.attention_implementation
        res_cls = nn.remat(ResBlock) if cfg.remat else ResBlock
        st_cls = nn.remat(SpatialTransformer) if cfg.remat else SpatialTransformer

        def transformer(ch: int, name: str) -> nn.Module:
            heads, dim_head = cfg.unet_heads(ch)
            return st_cls(
                heads, dim_head, cfg.unet_transformer_depth, attention_impl=impl, name=name, **conv
            )

        mc = cfg.unet_model_channels
        t = jnp.full((x.shape[0],), cfg.timestep, jnp.float32)
        emb = timestep_embedding(t, mc)
        emb = L.linear(cfg.unet_time_embed_dim, name="time_embed_0")(emb)
        emb = L.linear(cfg.unet_time_embed_dim, name="time_embed_2")(nn.silu(emb))

        h = L.conv(mc, 3, padding=1, name="input_blocks_0_0")(x)
        skips = [h]
        ds, block = 1, 1
        levels = cfg.unet_level_channels
        for level, ch in enumerate(levels):
            for _ in range(cfg.unet_num_res_blocks):
                h = res_cls(ch, name=f"input_blocks_{block}_0", **conv)(h, emb)
                if ds in cfg.unet_attention_resolutions:
                    h = transformer(ch, f"input_blocks_{block}_1")(h, context)
                skips.append(h)
                block += 1
            if level != len(levels) - 1:
                h = Downsample(name=f"input_blocks_{block}_0", **conv)(h)
                skips.append(h)
                ds *= 2
                block += 1

        h = res_cls(levels[-1], name="middle_block_0", **conv)(h, emb)
        h = transformer(levels[-1], "middle_block_1")(h, context)
        h = res_cls(levels[-1], name="middle_block_2", **conv)(h, emb)

        outs = []
        block = 0
        for level in reversed(range(len(levels))):
            ch = levels[level]
            for i in range(cfg.unet_num_res_blocks + 1):
                h = jnp.concatenate([h, skips.pop()], axis=-1)
                h = res_cls(ch, name=f"output_blocks_{block}_0", **conv)(h, emb)
                j = 1
                if ds in cfg.unet_attention_resolutions:
                    h = transformer(ch, f"output_blocks_{block}_1")(h, context)
                    j = 2
                if level and i == cfg.unet_num_res_blocks:
                    h = Upsample(name=f"output_blocks_{block}_{j}", **conv)(h)
                    ds //= 2
                if block in HIER_OUTPUT_BLOCKS:
                    outs.append(h)
                block += 1
        outs.append(h)
        return outs[::-1]
