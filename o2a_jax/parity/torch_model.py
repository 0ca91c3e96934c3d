"""One2Any in eager PyTorch over an official-layout state dict: the comparison baseline.

The official model code is not in this project, so `benchmarks/model_forward.py --torch` times
this and `python -m o2a_jax.compare --train-step` trains it: a functional re-statement of the
official model (written from the official state-dict layout and this project's Flax model, not
copied from the official sources) that runs the same torch operators the official eager code
runs, in the same order:
  VAE (ldm Encoder + quant_conv): F.conv2d, F.group_norm(32, eps 1e-6), x * sigmoid(x), the
    (0, 1, 0, 1) pad before each stride-2 conv, mid-block attention as bmm / softmax / bmm;
  UNet (ldm UNetModel, legacy=False): ResBlocks with GroupNorm32 in float32 and SiLU, the
    SpatialTransformer (GroupNorm eps 1e-6, 1x1 conv proj_in / proj_out, LayerNorm, attention
    as einsum / softmax / einsum per (batch x head), GEGLU with exact GELU), nearest x2
    upsampling + conv, stride-2 downsampling convs, the timestep embedding at t = timestep;
  OV9DEncoder fusion, TextAdapterDepth, the deconv decoder (bilinear x2 twice,
    align_corners=False) and last_layer_nocs, then clip to [0, 1].
BatchNorm runs as torch's BatchNorm2d: `train=True` normalises with the batch statistics and
updates this model's running statistics in place (momentum 0.1, unbiased variance).
`trainable_parameters()` gives the leaf tensors autograd differentiates (parity.torch_train).
`check_against_fixture` proves the equivalence numerically: on the official code's parity
fixture (weights, inputs and outputs written by the official PyTorch model) every intermediate
must agree within `FIXTURE_ATOL`; the benchmark refuses to time a port that does not.

Layout: NCHW float32 tensors, as the official model takes them. Needs torch (the `torch` extra).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import torch
import torch.nn.functional as F

from o2a_jax.models.config import ModelConfig
from o2a_jax.models.unet import HIER_OUTPUT_BLOCKS

VAE = "encoder.encoder_vq."
UNET = "encoder.unet.unet.diffusion_model."
FIXTURE_ATOL = 1e-4  # max abs error per fixture array (the fixture's float64 rerun: <= 4.3e-5)


class TorchOne2Any:
    """`forward(query_rgb, ref_cond)`: (B, 3, H, W), (B, 7, H, W) in [0, 1] -> outputs dict.

    `state_dict`: official key names -> arrays (numpy or torch), torch layouts.
    """

    def __init__(self, config: ModelConfig, state_dict: Mapping[str, object]):
        self.cfg = config
        self.sd = {
            k: (v if isinstance(v, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(v)))
            for k, v in state_dict.items()
        }
        for key in self.sd:  # updated in place by train-mode BatchNorm: never the caller's arrays
            if key.endswith((".running_mean", ".running_var")):
                self.sd[key] = self.sd[key].clone()
        self.train = False

    def trainable_parameters(self, frozen_prefixes: tuple[str, ...] = (VAE,)) -> dict:
        """{official key: leaf tensor requiring grad} of every weight / bias outside
        `frozen_prefixes` (default: the VAE); the model reads these tensors from then on (its
        running statistics and constant buffers are not parameters)."""
        params = {}
        for key, value in self.sd.items():
            if key.endswith((".weight", ".bias")) and not key.startswith(frozen_prefixes):
                self.sd[key] = params[key] = value.detach().clone().requires_grad_(True)
        return params

    # ---- layers -------------------------------------------------------------------------
    def _w(self, p: str) -> torch.Tensor:
        return self.sd[p + ".weight"]

    def _b(self, p: str) -> torch.Tensor | None:
        return self.sd.get(p + ".bias")

    def conv(self, x, p: str, stride: int = 1, padding: int = 0):
        return F.conv2d(x, self._w(p), self._b(p), stride, padding)

    def linear(self, x, p: str):
        return F.linear(x, self._w(p), self._b(p))

    def group_norm(self, x, p: str, groups: int, eps: float):
        return F.group_norm(x, groups, self._w(p), self._b(p), eps)

    def batch_norm(self, x, p: str):
        sd = self.sd
        return F.batch_norm(
            x, sd[p + ".running_mean"], sd[p + ".running_var"], self._w(p), self._b(p),
            self.train, 0.1, 1e-5,
        )  # fmt: skip

    # ---- VAE encoder ----------------------------------------------------------------------
    def vae_resblock(self, x, p: str):
        h = self.group_norm(x, p + ".norm1", 32, 1e-6)
        h = self.conv(h * torch.sigmoid(h), p + ".conv1", padding=1)
        h = self.group_norm(h, p + ".norm2", 32, 1e-6)
        h = self.conv(h * torch.sigmoid(h), p + ".conv2", padding=1)
        if p + ".nin_shortcut.weight" in self.sd:
            x = self.conv(x, p + ".nin_shortcut")
        return x + h

    def vae_attn(self, x, p: str):
        b, c, hh, ww = x.shape
        y = self.group_norm(x, p + ".norm", 32, 1e-6)
        q, k, v = (self.conv(y, f"{p}.{n}").reshape(b, c, hh * ww) for n in ("q", "k", "v"))
        w = torch.bmm(q.permute(0, 2, 1), k) * (c**-0.5)  # (B, HW, HW)
        w = torch.softmax(w, dim=2)
        a = torch.bmm(v, w.permute(0, 2, 1)).reshape(b, c, hh, ww)
        return x + self.conv(a, p + ".proj_out")

    def encode_query(self, query_rgb):
        cfg, p = self.cfg, VAE + "encoder."
        h = self.conv(query_rgb * 2.0 - 1.0, p + "conv_in", padding=1)
        res = cfg.vae_resolution
        last = len(cfg.vae_ch_mult) - 1
        for i in range(len(cfg.vae_ch_mult)):
            for j in range(cfg.vae_num_res_blocks):
                h = self.vae_resblock(h, f"{p}down.{i}.block.{j}")
                if res in cfg.vae_attn_resolutions:
                    h = self.vae_attn(h, f"{p}down.{i}.attn.{j}")
            if i != last:
                h = self.conv(F.pad(h, (0, 1, 0, 1)), f"{p}down.{i}.downsample.conv", stride=2)
                res //= 2
        h = self.vae_resblock(h, p + "mid.block_1")
        h = self.vae_attn(h, p + "mid.attn_1")
        h = self.vae_resblock(h, p + "mid.block_2")
        h = self.group_norm(h, p + "norm_out", 32, 1e-6)
        h = self.conv(h * torch.sigmoid(h), p + "conv_out", padding=1)
        moments = self.conv(h, VAE + "quant_conv")
        return moments[:, : cfg.vae_embed_dim]

    # ---- UNet -----------------------------------------------------------------------------
    def resblock(self, x, emb, p: str):
        h = self.group_norm(x.float(), p + ".in_layers.0", 32, 1e-5).type(x.dtype)
        h = self.conv(F.silu(h), p + ".in_layers.2", padding=1)
        h = h + self.linear(F.silu(emb), p + ".emb_layers.1")[:, :, None, None]
        h = self.group_norm(h.float(), p + ".out_layers.0", 32, 1e-5).type(h.dtype)
        h = self.conv(F.silu(h), p + ".out_layers.3", padding=1)
        if p + ".skip_connection.weight" in self.sd:
            x = self.conv(x, p + ".skip_connection")
        return x + h

    def attention(self, x, context, p: str, heads: int, dim_head: int):
        q = self.linear(x, p + ".to_q")
        k = self.linear(context, p + ".to_k")
        v = self.linear(context, p + ".to_v")
        b = x.shape[0]

        def split(t):  # 'b n (h d) -> (b h) n d'
            return (
                t.reshape(b, t.shape[1], heads, dim_head)
                .permute(0, 2, 1, 3)
                .reshape(b * heads, t.shape[1], dim_head)
            )

        q, k, v = split(q), split(k), split(v)
        sim = torch.einsum("bid,bjd->bij", q, k) * (dim_head**-0.5)
        out = torch.einsum("bij,bjd->bid", sim.softmax(dim=-1), v)
        out = (
            out.reshape(b, heads, -1, dim_head).permute(0, 2, 1, 3).reshape(b, -1, heads * dim_head)
        )
        return self.linear(out, p + ".to_out.0")

    def transformer(self, x, context, p: str, channels: int):
        heads, dim_head = self.cfg.unet_heads(channels)
        b, c, hh, ww = x.shape
        y = self.group_norm(x, p + ".norm", 32, 1e-6)
        y = self.conv(y, p + ".proj_in")
        y = y.permute(0, 2, 3, 1).reshape(b, hh * ww, -1)
        for d in range(self.cfg.unet_transformer_depth):
            t = f"{p}.transformer_blocks.{d}"
            ln = lambda z, n: F.layer_norm(z, (z.shape[-1],), self._w(n), self._b(n), 1e-5)  # noqa: E731
            n1 = ln(y, t + ".norm1")
            y = y + self.attention(n1, n1, t + ".attn1", heads, dim_head)
            y = y + self.attention(ln(y, t + ".norm2"), context, t + ".attn2", heads, dim_head)
            value, gate = self.linear(ln(y, t + ".norm3"), t + ".ff.net.0.proj").chunk(2, dim=-1)
            y = y + self.linear(value * F.gelu(gate), t + ".ff.net.2")
        y = y.reshape(b, hh, ww, -1).permute(0, 3, 1, 2).contiguous()
        return self.conv(y, p + ".proj_out") + x

    def timestep_embedding(self, batch: int):
        dim = self.cfg.unet_model_channels
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
        t = torch.full((batch,), float(self.cfg.timestep))
        args = t[:, None].float() * freqs[None]
        emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
        if dim % 2:
            emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
        return emb

    def unet(self, x, context):
        cfg, p = self.cfg, UNET
        emb = self.linear(self.timestep_embedding(x.shape[0]), p + "time_embed.0")
        emb = self.linear(F.silu(emb), p + "time_embed.2")
        levels = cfg.unet_level_channels
        h = self.conv(x, p + "input_blocks.0.0", padding=1)
        skips, ds, block = [h], 1, 1
        for level, ch in enumerate(levels):
            for _ in range(cfg.unet_num_res_blocks):
                h = self.resblock(h, emb, f"{p}input_blocks.{block}.0")
                if ds in cfg.unet_attention_resolutions:
                    h = self.transformer(h, context, f"{p}input_blocks.{block}.1", ch)
                skips.append(h)
                block += 1
            if level != len(levels) - 1:
                h = self.conv(h, f"{p}input_blocks.{block}.0.op", stride=2, padding=1)
                skips.append(h)
                ds, block = ds * 2, block + 1
        h = self.resblock(h, emb, p + "middle_block.0")
        h = self.transformer(h, context, p + "middle_block.1", levels[-1])
        h = self.resblock(h, emb, p + "middle_block.2")
        outs, block = [], 0
        for level in reversed(range(len(levels))):
            ch = levels[level]
            for i in range(cfg.unet_num_res_blocks + 1):
                h = torch.cat([h, skips.pop()], dim=1)
                h = self.resblock(h, emb, f"{p}output_blocks.{block}.0")
                j = 1
                if ds in cfg.unet_attention_resolutions:
                    h = self.transformer(h, context, f"{p}output_blocks.{block}.1", ch)
                    j = 2
                if level and i == cfg.unet_num_res_blocks:
                    h = F.interpolate(h, scale_factor=2, mode="nearest")
                    h = self.conv(h, f"{p}output_blocks.{block}.{j}.conv", padding=1)
                    ds //= 2
                if block in HIER_OUTPUT_BLOCKS:
                    outs.append(h)
                block += 1
        outs.append(h)
        return outs[::-1]

    # ---- reference encoder, fusion, decoder, head -------------------------------------------
    def encode_reference(self, ref_cond):
        p = "text_adapter.cond_encoder."
        x = ref_cond
        for i, (stride, pad) in enumerate(((2, 3), (4, 1), (4, 1))):
            x = F.relu(self.batch_norm(self.conv(x, f"{p}{i}.net.0", stride, pad), f"{p}{i}.net.1"))
        h = F.relu(self.batch_norm(self.conv(x, p + "3.conv1", padding=1), p + "3.bn1"))
        h = self.batch_norm(self.conv(h, p + "3.conv2", padding=1), p + "3.bn2")
        x = F.relu(h + x)
        b, c, hh, ww = x.shape
        tokens = x.reshape(b, c, hh * ww).permute(0, 2, 1)
        return tokens + self.sd["text_adapter.pos_embed.pe"][:, : hh * ww]

    def fusion(self, feats):
        g = self.cfg.fusion_groups
        a = self.conv(feats[0], "encoder.layer1.0", 2, 1)
        a = F.relu(self.group_norm(a, "encoder.layer1.1", g, 1e-5))
        a = self.conv(a, "encoder.layer1.3", 2, 1)
        b = self.conv(feats[1], "encoder.layer2.0", 2, 1)
        up = F.interpolate(feats[3], scale_factor=2, mode="nearest")
        concat = torch.cat([a, b, feats[2], up], dim=1)
        y = self.conv(concat, "encoder.out_layer.0")
        return F.relu(self.group_norm(y, "encoder.out_layer.1", g, 1e-5)), concat

    def decoder(self, x):
        cfg = self.cfg
        pads = {4: (1, 0), 3: (1, 1), 2: (0, 0)}
        for i, k in enumerate(cfg.decoder_deconv_kernels):
            pad, out_pad = pads[k]
            x = F.conv_transpose2d(
                x, self._w(f"decoder.deconv_layers.{3 * i}"), None, 2, pad, out_pad
            )
            x = F.relu(self.batch_norm(x, f"decoder.deconv_layers.{3 * i + 1}"))
        x = self.conv(x, "decoder.conv_layers.0", padding=1)
        x = F.relu(self.batch_norm(x, "decoder.conv_layers.1"))
        for _ in range(2):
            x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
        return x

    def forward(self, query_rgb, ref_cond, *, train: bool = False) -> dict[str, torch.Tensor]:
        """`train`: BatchNorm with batch statistics, running statistics updated in place."""
        self.train = train
        tokens = self.encode_reference(ref_cond)
        latents = self.encode_query(query_rgb)
        hier = self.unet(latents, tokens)
        fused, concat = self.fusion(hier)
        dec = self.decoder(fused)
        preclip = self.conv(F.relu(self.conv(dec, "last_layer_nocs.0", padding=1)),
                            "last_layer_nocs.2", padding=1)  # fmt: skip
        return {
            "vae_latents": latents, "ref_tokens": tokens,
            **{f"unet_hier_{i}": h for i, h in enumerate(hier)},
            "fusion_concat": concat, "fused_features": fused, "decoder_out": dec,
            "pred_nocs_preclip": preclip, "pred_nocs": preclip.clamp(0.0, 1.0),
        }  # fmt: skip


def fixture_errors(
    fixture_dir: str, state_dict: Mapping[str, object] | None = None
) -> dict[str, float]:
    """{array: max abs error} of the port against an official parity fixture (its config.json,
    inputs.npz and outputs.npz), with the fixture's weights or `state_dict` in their place."""
    import json
    from pathlib import Path

    d = Path(fixture_dir)
    cfg = ModelConfig.from_official(json.loads((d / "config.json").read_text()))
    if state_dict is None:
        state_dict = dict(np.load(d / "state_dict.npz"))
    inputs = np.load(d / "inputs.npz")
    want = np.load(d / "outputs.npz")
    model = TorchOne2Any(cfg, state_dict)
    query, ref = (torch.from_numpy(inputs[k]) for k in ("query_rgb", "ref_cond"))
    with torch.inference_mode():
        got = model.forward(query, ref)
    return {k: float(np.abs(got[k].numpy() - want[k]).max()) for k in want.files}


def check_against_fixture(fixture_dir: str) -> dict[str, float]:
    """`fixture_errors`; raises AssertionError if any exceeds FIXTURE_ATOL (the port then is not
    the official model and must not be timed)."""
    errors = fixture_errors(fixture_dir)
    bad = {k: v for k, v in errors.items() if not v <= FIXTURE_ATOL}
    if bad:
        raise AssertionError(f"torch port differs from the official fixture {fixture_dir}: {bad}")
    return errors
