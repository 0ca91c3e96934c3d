"""One2Any heads: OV9DEncoder fusion of the UNet maps, the deconv decoder and the ROC head.

Fusion (torch `encoder.layer1/layer2/out_layer`): layer1 = conv3x3 s2 -> GroupNorm(16) -> ReLU ->
conv3x3 s2 on the latent-resolution map, layer2 = conv3x3 s2 on the 1/2 map; concatenated with
the 1/4 map and the nearest-x2-upsampled 1/8 map, then out_layer = conv1x1 -> GroupNorm(16) ->
ReLU. Decoder: num_deconv x [ConvTranspose2d (no bias), BatchNorm, ReLU], conv3x3 + BatchNorm +
ReLU, bilinear x2 (align_corners=False) twice. ROC head (`last_layer_nocs`): conv3x3, ReLU,
conv3x3 -> 3 channels, computed in float32. Initialisation as the official code: the fusion
convs trunc_normal(std 0.02) and the decoder's convs normal(std 0.001), biases zero
(`nn.init.FUSION_INIT`, `DECODER_INIT`); the ROC head torch's default.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from o2a_jax.models.config import ModelConfig
from o2a_jax.nn.init import DECODER_INIT, FUSION_INIT
from o2a_jax.nn.layers import ConvPolicyModule
from o2a_jax.nn.resize import upsample_bilinear, upsample_nearest

# Official Decoder._get_deconv_cfg: kernel -> (padding, output_padding).
DECONV_CFG = {4: (1, 0), 3: (1, 1), 2: (0, 0)}


class Fusion(ConvPolicyModule):
    """OV9DEncoder layers: 4 UNet maps -> (fused (B, H/32, W/32, out_dim), concat)."""

    config: ModelConfig

    @nn.compact
    def __call__(self, feats: list[jax.Array]) -> tuple[jax.Array, jax.Array]:
        cfg, L = self.config, self.layers
        p0, p1, _ = cfg.fusion_ldm_prior
        g, eps = cfg.fusion_groups, 1e-5
        s2 = dict(stride=2, padding=1, weight_init=FUSION_INIT)
        a = L.conv(p0, 3, name="layer1_0", **s2)(feats[0])
        a = nn.relu(L.group_norm(g, eps, name="layer1_1")(a))
        a = L.conv(p0, 3, name="layer1_3", **s2)(a)
        b = L.conv(p1, 3, name="layer2_0", **s2)(feats[1])
        up = upsample_nearest(feats[3], 2)
        concat = jnp.concatenate([a, b, feats[2], up], axis=-1)
        y = L.conv(cfg.fusion_out_dim, 1, name="out_layer_0", weight_init=FUSION_INIT)(concat)
        y = nn.relu(L.group_norm(g, eps, name="out_layer_1")(y))
        return y, concat


class Decoder(ConvPolicyModule):
    """(B, h, w, out_dim) -> (B, 32h, 32w, embed_dim) (for 3 deconvs of stride 2)."""

    config: ModelConfig

    @nn.compact
    def __call__(self, x: jax.Array, *, train: bool) -> jax.Array:
        cfg, L = self.config, self.layers
        axis = cfg.bn_axis_name
        for i, (filters, k) in enumerate(
            zip(cfg.decoder_num_filters, cfg.decoder_deconv_kernels, strict=True)
        ):
            pad, out_pad = DECONV_CFG[k]
            x = L.conv_transpose(
                filters,
                k,
                2,
                pad,
                out_pad,
                use_bias=False,
                weight_init=DECODER_INIT,
                name=f"deconv_layers_{3 * i}",
            )(x)
            bn = L.batch_norm(name=f"deconv_layers_{3 * i + 1}", axis_name=axis)
            x = nn.relu(bn(x, train=train))
        x = L.conv(cfg.embed_dim, 3, padding=1, weight_init=DECODER_INIT, name="conv_layers_0")(x)
        x = nn.relu(L.batch_norm(name="conv_layers_1", axis_name=axis)(x, train=train))
        return upsample_bilinear(upsample_bilinear(x, 2), 2)


class ROCHead(ConvPolicyModule):
    """last_layer_nocs: (B, H, W, embed_dim) -> (B, H, W, 3) float32, before the clip."""

    config: ModelConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        L = self.layers
        h = nn.relu(L.conv(self.config.embed_dim, 3, padding=1, name="layers_0")(x))
        last = L.conv(3, 3, padding=1, dtype=jnp.float32, name="layers_2")
        return last(h.astype(jnp.float32))
