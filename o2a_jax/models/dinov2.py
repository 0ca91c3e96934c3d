"""DINOv2 ViT query features (the official `--dino` option), NHWC, frozen, user-supplied weights.

Official behaviour (One2Any `models/model.py`, DINOv2 hub `dinov2_vitl14`): the query RGB in
[0, 1] (B, H, W, 3) is zero-padded at the bottom / right to multiples of the patch (14), then
normalised with the ImageNet mean / std (so the padding becomes -mean / std); the ViT's last
block output, after the final LayerNorm, without the class token, is the (H/14, W/14) patch
map; it is sampled bilinearly (grid_sample, align_corners=True) at the points
(32 i / H_pad * 2 - 1, 32 j / W_pad * 2 - 1), i < H // 32, j < W // 32, giving the
(B, H/32, W/32, 1024) map concatenated after the fused features. The ViT runs without
gradients and its parameters are never trained (here: the always-frozen `dino` group of
o2a_jax.run_config).

Module tree = the hub's DinoVisionTransformer (block_chunks=0): `cls_token`, `pos_embed`
(root parameters), `patch_embed/proj` (14 x 14 stride-14 conv), `blocks_{i}` with `norm1`,
`attn/qkv`, `attn/proj`, `ls1`, `norm2`, `mlp/fc1`, `mlp/fc2`, `ls2`, and `norm`; LayerNorm eps
1e-6, exact GELU, LayerScale. The position table (1 + G*G entries) is resized to the patch grid
by torch's bicubic interpolation (A = -0.75, align_corners=False, no antialias) with the hub's
scale factors (n + 0.1) / G, and used as it is when the grid is G x G.

Choices: the two resamplings are static matrices applied in float32 at the highest matmul
precision; their coordinates are computed in float64 (torch: float32).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from o2a_jax.models.config import ModelConfig
from o2a_jax.nn.attention import multi_head_attention
from o2a_jax.nn.layers import ConvPolicyModule, DtypeModule

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
FEATURE_STRIDE = 32  # the official sampling grid: one point per 32 query pixels
POS_OFFSET = 0.1  # the hub's interpolate_offset
CUBIC_A = -0.75  # torch's bicubic coefficient
_EPS = 1e-6


def cubic_kernel(x: np.ndarray) -> np.ndarray:
    """Torch's cubic convolution weight at distance x (A = -0.75), zero for |x| >= 2."""
    x = np.abs(x)
    near = ((CUBIC_A + 2) * x - (CUBIC_A + 3)) * x * x + 1
    far = ((CUBIC_A * x - 5 * CUBIC_A) * x + 8 * CUBIC_A) * x - 4 * CUBIC_A
    return np.where(x <= 1, near, np.where(x < 2, far, 0.0))


def bicubic_matrix(in_size: int, out_size: int, scale: float) -> np.ndarray:
    """(out_size, in_size) float64: torch bicubic resampling (align_corners=False) with
    `scale_factor=scale`: source coordinate (o + 0.5) / scale - 0.5, four taps clamped to the
    border."""
    src = (np.arange(out_size) + 0.5) / scale - 0.5
    base = np.floor(src)
    rows = np.arange(out_size)
    out = np.zeros((out_size, in_size))
    for tap in range(-1, 3):
        index = np.clip(base + tap, 0, in_size - 1).astype(np.int64)
        np.add.at(out, (rows, index), cubic_kernel(src - base - tap))
    return out


def grid_sample_matrix(size: int, padded: int, points: int) -> np.ndarray:
    """(points, size) float64: grid_sample (bilinear, align_corners=True, zero padding) of a
    `size` axis at the official points 32 i / padded * 2 - 1, i < points."""
    coord = FEATURE_STRIDE * np.arange(points) / padded * (size - 1)
    low = np.floor(coord).astype(np.int64)
    frac = coord - low
    out = np.zeros((points, size))
    for index, weight in ((low, 1.0 - frac), (low + 1, frac)):
        inside = index < size
        out[np.arange(points)[inside], index[inside]] += weight[inside]
    return out


def resample(x: jax.Array, rows: np.ndarray, cols: np.ndarray) -> jax.Array:
    """Separable linear resampling of x (B, H, W, C) by rows (H', H) and cols (W', W):
    (B, H', W', C) float32."""
    hi = jax.lax.Precision.HIGHEST
    x = jnp.einsum("ih,bhwc->biwc", jnp.asarray(rows, jnp.float32), x, precision=hi)
    return jnp.einsum("jw,biwc->bijc", jnp.asarray(cols, jnp.float32), x, precision=hi)


def padded_side(side: int, patch: int) -> int:
    """The side rounded up to a multiple of the patch."""
    return -(-side // patch) * patch


def dinov2_input(query_rgb: jax.Array, patch: int) -> jax.Array:
    """query_rgb (B, H, W, 3) in [0, 1] -> zero-padded to patch multiples, then ImageNet
    normalised: (B, H_pad, W_pad, 3) float32."""
    _, h, w, _ = query_rgb.shape
    pad = ((0, 0), (0, padded_side(h, patch) - h), (0, padded_side(w, patch) - w), (0, 0))
    x = jnp.pad(query_rgb.astype(jnp.float32), pad)
    return (x - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)


def sample_features(tokens: jax.Array, height: int, width: int, patch: int) -> jax.Array:
    """Patch map (B, H_pad/p, W_pad/p, C) of a height x width query -> the official sampling
    (B, height // 32, width // 32, C) float32."""
    _, gh, gw, _ = tokens.shape
    rows = grid_sample_matrix(gh, padded_side(height, patch), height // FEATURE_STRIDE)
    cols = grid_sample_matrix(gw, padded_side(width, patch), width // FEATURE_STRIDE)
    return resample(tokens.astype(jnp.float32), rows, cols)


def position_table(pos_embed: jax.Array, rows: int, cols: int) -> jax.Array:
    """The hub's interpolate_pos_encoding: (1, 1 + G*G, C) -> (1, 1 + rows*cols, C) float32."""
    grid = int(round((pos_embed.shape[1] - 1) ** 0.5))
    table = pos_embed.astype(jnp.float32)
    if rows == cols == grid:
        return table
    patch = table[:, 1:].reshape(1, grid, grid, -1)
    ry = bicubic_matrix(grid, rows, (rows + POS_OFFSET) / grid)
    rx = bicubic_matrix(grid, cols, (cols + POS_OFFSET) / grid)
    patch = resample(patch, ry, rx).reshape(1, rows * cols, -1)
    return jnp.concatenate([table[:, :1], patch], axis=1)


class LayerScale(nn.Module):
    """x * scale per channel (torch LayerScale `gamma`)."""

    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        scale = self.param("scale", nn.initializers.ones, (x.shape[-1],), self.param_dtype)
        return x * scale.astype(x.dtype)


class ViTAttention(DtypeModule):
    """Self-attention with a fused qkv Linear (channels [q | k | v], heads split as
    head * dim_head + d) and an output `proj`: (B, N, C) -> (B, N, C)."""

    num_heads: int
    attention_impl: str | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        L = self.layers
        c = x.shape[-1]
        qkv = L.linear(3 * c, name="qkv")(x).astype(self.dtype)
        q, k, v = jnp.split(qkv, 3, axis=-1)
        a = multi_head_attention(q, k, v, self.num_heads, implementation=self.attention_impl)
        return L.linear(c, name="proj")(a.astype(x.dtype))


class Mlp(DtypeModule):
    """fc1 -> exact GELU -> fc2."""

    hidden: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        L = self.layers
        h = jax.nn.gelu(L.linear(self.hidden, name="fc1")(x), approximate=False)
        return L.linear(x.shape[-1], name="fc2")(h)


class ViTBlock(DtypeModule):
    """x += ls1(attn(norm1(x))); x += ls2(mlp(norm2(x))) (drop path 0)."""

    num_heads: int
    mlp_ratio: int
    attention_impl: str | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        L, pdt = self.layers, self.param_dtype
        h = L.layer_norm(_EPS, name="norm1")(x)
        h = ViTAttention(
            self.num_heads, attention_impl=self.attention_impl, name="attn", **L.dtypes
        )(h)
        x = x + LayerScale(pdt, name="ls1")(h)
        h = Mlp(self.mlp_ratio * x.shape[-1], name="mlp", **L.dtypes)(
            L.layer_norm(_EPS, name="norm2")(x)
        )
        return x + LayerScale(pdt, name="ls2")(h)


class PatchEmbed(ConvPolicyModule):
    """p x p stride-p conv `proj`: (B, H, W, 3) -> (B, H/p, W/p, C)."""

    features: int
    patch: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return self.layers.conv(self.features, self.patch, stride=self.patch, name="proj")(x)


class DINOv2(ConvPolicyModule):
    """The DINOv2 ViT: normalised image (B, H, W, 3), H and W multiples of the patch ->
    last block's LayerNormed patch tokens (B, H/p, W/p, dinov2_embed_dim), in x's dtype."""

    config: ModelConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg, L = self.config, self.layers
        c, g = cfg.dinov2_embed_dim, cfg.dinov2_pos_grid
        cls = self.param("cls_token", nn.initializers.zeros, (1, 1, c), self.param_dtype)
        pos = self.param("pos_embed", nn.initializers.zeros, (1, 1 + g * g, c), self.param_dtype)
        patches = PatchEmbed(c, cfg.dinov2_patch_size, name="patch_embed", **L.numerics)(x)
        b, h, w, _ = patches.shape
        tokens = jnp.concatenate(
            [jnp.broadcast_to(cls.astype(x.dtype), (b, 1, c)), patches.reshape(b, h * w, c)], 1
        )
        tokens = tokens + position_table(pos, h, w).astype(x.dtype)
        for i in range(cfg.dinov2_depth):
            tokens = ViTBlock(
                cfg.dinov2_num_heads,
                cfg.dinov2_mlp_ratio,
                attention_impl=cfg.attention_implementation,
                name=f"blocks_{i}",
                **L.dtypes,
            )(tokens)
        tokens = L.layer_norm(_EPS, name="norm")(tokens)
        return tokens[:, 1:].reshape(b, h, w, c)
