"""Reference object encoder (ROE, the official TextAdapterDepth): ref_cond -> context tokens.

ref_cond (B, H, W, 7) = [ref RGB, ref ROC, mask] -> cond_encoder (three Conv+BatchNorm+ReLU
stages and a ResNet BasicBlock) -> (B, H/32, W/32, text_dim) flattened row-major over (h, w)
into N tokens, plus the first N rows of the sinusoidal positional table -> (B, N, text_dim).

The positional table is a constant of the model (not a parameter; torch keeps it as the
`pos_embed.pe` buffer, which the converter checks against `sinusoidal_position_table`).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from o2a_jax.models.config import ModelConfig
from o2a_jax.nn.embedding import sinusoidal_position_table
from o2a_jax.nn.layers import ConvPolicyModule

# (kernel, stride, padding) of the three conv stages of the official cond_encoder.
ROE_STAGES = ((7, 2, 3), (3, 4, 1), (3, 4, 1))


class ConvBNReLU(ConvPolicyModule):
    """net_0 = Conv2d(k, s, p), net_1 = BatchNorm2d, then ReLU."""

    features: int
    kernel_size: int
    stride: int
    padding: int
    bn_axis_name: str | None = None

    @nn.compact
    def __call__(self, x: jax.Array, *, train: bool) -> jax.Array:
        L = self.layers
        x = L.conv(self.features, self.kernel_size, self.stride, self.padding, name="net_0")(x)
        bn = L.batch_norm(name="net_1", axis_name=self.bn_axis_name)
        return nn.relu(bn(x, train=train))


class BasicBlock(ConvPolicyModule):
    """ResNet BasicBlock with biased convs: relu(x + bn2(conv2(relu(bn1(conv1(x))))))."""

    bn_axis_name: str | None = None

    @nn.compact
    def __call__(self, x: jax.Array, *, train: bool) -> jax.Array:
        L = self.layers
        c = x.shape[-1]
        h = L.conv(c, 3, padding=1, name="conv1")(x)
        h = nn.relu(L.batch_norm(name="bn1", axis_name=self.bn_axis_name)(h, train=train))
        h = L.conv(c, 3, padding=1, name="conv2")(h)
        h = L.batch_norm(name="bn2", axis_name=self.bn_axis_name)(h, train=train)
        return nn.relu(h + x)


class ReferenceEncoder(ConvPolicyModule):
    """TextAdapterDepth: (B, H, W, c_in) -> tokens (B, (H/32) * (W/32), text_dim)."""

    config: ModelConfig

    @nn.compact
    def __call__(self, ref_cond: jax.Array, *, train: bool) -> jax.Array:
        cfg = self.config
        conv = dict(self.layers.numerics, bn_axis_name=cfg.bn_axis_name)
        widths = (cfg.roe_hidden_channels, cfg.roe_hidden_channels, cfg.roe_text_dim)
        x = ref_cond
        for i, (width, (k, s, p)) in enumerate(zip(widths, ROE_STAGES, strict=True)):
            x = ConvBNReLU(width, k, s, p, name=f"cond_encoder_{i}", **conv)(x, train=train)
        x = BasicBlock(name="cond_encoder_3", **conv)(x, train=train)
        b, h, w, c = x.shape
        n = h * w
        if n > cfg.roe_pos_max_len:
            raise ValueError(
                f"reference tokens: {n} tokens exceed roe_pos_max_len={cfg.roe_pos_max_len}"
            )
        table = sinusoidal_position_table(cfg.roe_pos_max_len, c)[:n]
        return (x.reshape(b, n, c) + jnp.asarray(table)[None]).astype(x.dtype)
