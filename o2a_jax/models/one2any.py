"""The composed One2Any model: query RGB (or its VAE latent) + reference condition -> ROC map.

Top-level modules (Flax variable tree): `vae` (frozen SD VAE encoder + quant_conv), `unet`,
`fusion` (OV9DEncoder layers), `ref_encoder` (ROE / TextAdapterDepth), `decoder`, `roc_head`,
and with `query_features="vae+dinov2"` `dino` (frozen DINOv2 ViT, o2a_jax.models.dinov2).
BatchNorm statistics live in `batch_stats` (ref_encoder and decoder).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from o2a_jax.models.config import ModelConfig
from o2a_jax.models.dinov2 import DINOv2, dinov2_input, sample_features
from o2a_jax.models.heads import Decoder, Fusion, ROCHead
from o2a_jax.models.ref_encoder import ReferenceEncoder
from o2a_jax.models.unet import UNet
from o2a_jax.models.vae_encoder import VAEEncoder
from o2a_jax.nn.kernel_policy import ConvPolicy
from o2a_jax.nn.layers import Layers

IMAGE_MULTIPLE = 64


def _check_floating(name: str, x: Any, values: str = "") -> None:
    """ValueError naming `name` unless x has a floating dtype (bfloat16 included); `values`
    follows "expected a floating dtype" in the message (e.g. the value range)."""
    dtype = np.dtype(x.dtype) if hasattr(x, "dtype") else np.asarray(x).dtype
    if not np.issubdtype(dtype, np.floating) and dtype != jnp.bfloat16:
        raise ValueError(f"{name}: expected a floating dtype{values}, got {dtype}")


def _check_image(name: str, x: Any, channels: int) -> None:
    shape = tuple(np.shape(x))
    if len(shape) != 4 or shape[-1] != channels:
        raise ValueError(f"{name}: expected shape (B, H, W, {channels}) NHWC, got {shape}")
    _check_floating(name, x, " with values in [0, 1]")
    _, h, w, _ = shape
    if h % IMAGE_MULTIPLE or w % IMAGE_MULTIPLE or h == 0 or w == 0:
        raise ValueError(
            f"{name}: image side must be a positive multiple of {IMAGE_MULTIPLE}, got {h}x{w}"
        )


def check_inputs(query_rgb: Any, ref_cond: Any | None = None) -> None:
    """Validate model inputs (concrete shapes/dtypes; works on arrays and tracers).

    query_rgb: (B, H, W, 3) float in [0, 1]; ref_cond: (B, H, W, 7) float = [ref RGB in [0, 1],
    ref ROC in [0, 1], mask in {0, 1}], same B, H, W as query_rgb. H and W multiples of 64.
    Raises ValueError naming the argument and what was expected.
    """
    _check_image("query_rgb", query_rgb, 3)
    if ref_cond is None:
        return
    _check_image("ref_cond", ref_cond, 7)
    if tuple(np.shape(ref_cond))[:3] != tuple(np.shape(query_rgb))[:3]:
        raise ValueError(
            f"ref_cond: expected batch and size {tuple(np.shape(query_rgb))[:3]} of query_rgb, "
            f"got {tuple(np.shape(ref_cond))[:3]}"
        )


def query_latent_shape(config: ModelConfig, image_size: int) -> tuple[int, int, int]:
    """(h, w, vae_embed_dim) of the query latent of an `image_size` crop: the VAE encoder halves
    the side at each level but the last (8x for the four SD levels)."""
    factor = 2 ** (len(config.vae_ch_mult) - 1)
    return image_size // factor, image_size // factor, config.vae_embed_dim


def check_latents(query_latent: Any, ref_cond: Any, config: ModelConfig) -> None:
    """query_latent must be (B, H/f, W/f, vae_embed_dim) floating for ref_cond (B, H, W, 7)
    (`query_latent_shape`); ValueError naming what was expected."""
    _check_image("ref_cond", ref_cond, 7)
    b, h, _, _ = tuple(np.shape(ref_cond))
    want = (b, *query_latent_shape(config, h))
    shape = tuple(np.shape(query_latent))
    if shape != want:
        raise ValueError(
            f"query_latent: expected shape {want} (the VAE latent of ref_cond's {h}x{h} "
            f"crops), got {shape}"
        )
    _check_floating("query_latent", query_latent)


def check_tokens(ref_tokens: Any, batch: int, config: ModelConfig) -> None:
    """ref_tokens must be (B, N, roe_text_dim) with the query's batch size."""
    shape = tuple(np.shape(ref_tokens))
    if len(shape) != 3 or shape[0] != batch or shape[2] != config.roe_text_dim:
        raise ValueError(
            f"ref_tokens: expected shape ({batch}, N, {config.roe_text_dim}), got {shape}"
        )


class One2Any(nn.Module):
    """One2Any (CVPR 2025). NHWC in, NHWC out.

    `dtype` / `param_dtype` / `conv_policy` default to the config's (`conv_policy`: the conv
    algorithms, o2a_jax.nn.kernel_policy; "auto" resolves for the platform compiled for).
    `dtype` is the operand dtype of every convolution, matmul and attention (accumulation in
    float32); activations between layers (residual sums, norm outputs) are kept in
    `config.activation_dtype` (float32 by default); norm statistics, the ROC head's last conv,
    the outputs and the clip are float32.

    Outputs (dict): "pred_nocs" (B,H,W,3) float32 clipped to [0, 1], "pred_nocs_preclip"
    (B,H,W,3) float32; with
    `return_intermediates=True` also vae_latents (B,H/8,W/8,4), ref_tokens (B,N,C),
    unet_hier_0..3, fusion_concat, fused_features, decoder_out (names as the torch fixture).

    With `query_is_latent=True` the first input is the query's VAE latent (`encode_query`'s
    output, e.g. precomputed once per pair by `o2a-shards latents`) and the VAE is not run;
    the `vae` parameters stay in the variable tree, unused. A `vae+dinov2` model needs the
    query RGB (its DINOv2 reads the image), so it refuses a latent query; its intermediates
    add dino_features (B,H/32,W/32,dinov2_embed_dim), concatenated after fused_features.
    """

    config: ModelConfig
    dtype: Any = None
    param_dtype: Any = None
    conv_policy: ConvPolicy | None = None

    def setup(self) -> None:
        cfg = self.config
        dt = self.dtype if self.dtype is not None else cfg.compute_dtype
        pdt = self.param_dtype if self.param_dtype is not None else cfg.storage_dtype
        policy = self.conv_policy if self.conv_policy is not None else cfg.conv_policy
        kw = Layers(dt, pdt, policy).numerics
        self.vae = VAEEncoder(cfg, **kw)
        self.unet = UNet(cfg, **kw)
        self.fusion = Fusion(cfg, **kw)
        self.ref_encoder = ReferenceEncoder(cfg, **kw)
        self.decoder = Decoder(cfg, **kw)
        self.roc_head = ROCHead(cfg, **kw)
        if cfg.uses_dinov2:
            self.dino = DINOv2(cfg, **kw)

    def encode_query(self, query_rgb: jax.Array) -> jax.Array:
        """query_rgb (B,H,W,3) in [0, 1] -> VAE latent mean (B, H/8, W/8, vae_embed_dim), in
        the activation dtype."""
        check_inputs(query_rgb)
        return self.vae((query_rgb * 2.0 - 1.0).astype(self.config.activations))

    def encode_dinov2(self, query_rgb: jax.Array) -> jax.Array:
        """query_rgb (B,H,W,3) in [0, 1] -> DINOv2 features on the fused map's grid
        (B, H/32, W/32, dinov2_embed_dim) float32 (o2a_jax.models.dinov2)."""
        _, h, w, _ = query_rgb.shape
        patch = self.config.dinov2_patch_size
        tokens = self.dino(dinov2_input(query_rgb, patch).astype(self.config.activations))
        return sample_features(tokens, h, w, patch)

    def encode_reference(self, ref_cond: jax.Array, *, train: bool = False) -> jax.Array:
        """ref_cond (B,H,W,7) -> reference tokens (B, H/32 * W/32, roe_text_dim), in the
        activation dtype."""
        _check_image("ref_cond", ref_cond, 7)
        return self.ref_encoder(ref_cond.astype(self.config.activations), train=train)

    def predict_from_tokens(
        self,
        query_rgb: jax.Array,
        ref_tokens: jax.Array,
        *,
        train: bool,
        return_intermediates: bool = False,
    ) -> dict[str, jax.Array]:
        """Query image + precomputed reference tokens -> outputs dict (see class docstring)."""
        dino = self.encode_dinov2(query_rgb) if self.config.uses_dinov2 else None
        return self.predict_from_latents(
            self.encode_query(query_rgb),
            ref_tokens,
            train=train,
            dino_features=dino,
            return_intermediates=return_intermediates,
        )

    def predict_from_latents(
        self,
        latents: jax.Array,
        ref_tokens: jax.Array,
        *,
        train: bool,
        dino_features: jax.Array | None = None,
        return_intermediates: bool = False,
    ) -> dict[str, jax.Array]:
        """Query VAE latent (B, H/8, W/8, vae_embed_dim) + reference tokens (+ for a
        `vae+dinov2` model `encode_dinov2`'s features, required) -> outputs dict; the latent
        is cast to the activation dtype (a float32 copy of `encode_query`'s output gives the
        same forward)."""
        check_tokens(ref_tokens, latents.shape[0], self.config)
        if (dino_features is None) == self.config.uses_dinov2:
            raise ValueError(
                f"dino_features: query_features {self.config.query_features!r} "
                + ("needs encode_dinov2's features" if dino_features is None else "takes none")
            )
        latents = latents.astype(self.config.activations)
        hier = self.unet(latents, ref_tokens.astype(self.config.activations))
        fused, concat = self.fusion(hier)
        decoder_in = fused
        if dino_features is not None:
            decoder_in = jnp.concatenate([fused, dino_features.astype(fused.dtype)], axis=-1)
        dec = self.decoder(decoder_in, train=train)
        preclip = self.roc_head(dec).astype(jnp.float32)
        out = {"pred_nocs": jnp.clip(preclip, 0.0, 1.0), "pred_nocs_preclip": preclip}
        if return_intermediates:
            out.update(
                vae_latents=latents,
                ref_tokens=ref_tokens,
                fusion_concat=concat,
                fused_features=fused,
                decoder_out=dec,
                **{f"unet_hier_{i}": h for i, h in enumerate(hier)},
            )
            if dino_features is not None:
                out["dino_features"] = dino_features
        return out

    def __call__(
        self,
        query: jax.Array,
        ref_cond: jax.Array,
        *,
        train: bool,
        query_is_latent: bool = False,
        return_intermediates: bool = False,
    ) -> dict[str, jax.Array]:
        """query (B,H,W,3) RGB in [0,1] (or, with `query_is_latent`, its VAE latent
        (B,H/8,W/8,vae_embed_dim)), ref_cond (B,H,W,7) -> outputs dict."""
        if query_is_latent:
            if self.config.uses_dinov2:
                raise ValueError(
                    "query: query_features 'vae+dinov2' needs the query RGB (DINOv2 reads the "
                    "image); a precomputed VAE latent cannot feed it"
                )
            check_latents(query, ref_cond, self.config)
        else:
            check_inputs(query, ref_cond)
        tokens = self.encode_reference(ref_cond, train=train)
        predict = self.predict_from_latents if query_is_latent else self.predict_from_tokens
        return predict(query, tokens, train=train, return_intermediates=return_intermediates)
