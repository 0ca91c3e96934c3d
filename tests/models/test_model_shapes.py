"""Model structure: official parameter counts, golden paths, input validation, tiny forward,
remat equivalence. Full-size shapes come from jax.eval_shape (nothing is allocated)."""

from __future__ import annotations

import re

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from o2a_jax.config import ConfigError
from o2a_jax.models.config import ModelConfig, preset, sd15, tiny
from o2a_jax.models.one2any import One2Any, check_inputs
from o2a_jax.models.structure import host_init, model_structure
from o2a_jax.models.unet import ResBlock, UNet

# one2any_param_counts.md (official torch model at SD-1.5 size).
OFFICIAL_PARAMS = {
    "vae": 34_163_664,
    "unet": 859_508_800,
    "fusion/layer1": 1_844_480,
    "fusion/layer2": 3_687_040,
    "fusion/out_layer": 5_411_328,
    "ref_encoder": 11_700_608,
    "decoder": 260_864,
    "roc_head": 337_155,
}
# Torch buffer elements: ref_encoder 312,325 = 307,200 (pos_embed.pe, a model constant here)
# + 5,120 BatchNorm running stats + 5 counters; decoder 580 = 576 running stats + 4 counters.
OFFICIAL_BATCH_STATS = {"ref_encoder": 5_120, "decoder": 576}


def _component(path: str) -> str:
    parts = path.split("/")
    if parts[1] == "fusion":
        return "fusion/" + parts[2].rsplit("_", 1)[0]
    return parts[1]


@pytest.fixture(scope="module")
def sd15_leaves():
    return model_structure(sd15())[0]


def test_sd15_parameter_counts_match_official(sd15_leaves):
    counts: dict[tuple[str, str], int] = {}
    for path, leaf in sd15_leaves.items():
        key = (path.split("/")[0], _component(path))
        counts[key] = counts.get(key, 0) + int(np.prod(leaf.shape))
    params = {c: n for (col, c), n in counts.items() if col == "params"}
    stats = {c: n for (col, c), n in counts.items() if col == "batch_stats"}
    assert params == OFFICIAL_PARAMS
    assert stats == OFFICIAL_BATCH_STATS
    assert sum(params.values()) == 916_913_959 - 20  # total minus the unused post_quant_conv


GOLDEN = {
    "params/vae/encoder/conv_in/kernel": (3, 3, 3, 128),
    "params/vae/encoder/down_0/downsample/conv/kernel": (3, 3, 128, 128),
    "params/vae/encoder/mid/attn_1/q/kernel": (1, 1, 512, 512),
    "params/vae/quant_conv/kernel": (1, 1, 8, 8),
    "params/unet/time_embed_0/kernel": (320, 1280),
    "params/unet/input_blocks_1_1/transformer_blocks_0/attn2/to_k/kernel": (768, 320),
    "params/unet/input_blocks_1_1/transformer_blocks_0/ff/net_0/proj/kernel": (320, 2560),
    "params/unet/middle_block_1/proj_in/kernel": (1, 1, 1280, 1280),
    "params/unet/output_blocks_2_1/conv/kernel": (3, 3, 1280, 1280),
    "params/unet/output_blocks_11_0/skip_connection/kernel": (1, 1, 640, 320),
    "params/fusion/out_layer_0/kernel": (1, 1, 3520, 1536),
    "params/ref_encoder/cond_encoder_0/net_0/kernel": (7, 7, 7, 128),
    "batch_stats/ref_encoder/cond_encoder_3/bn2/var": (768,),
    "params/decoder/deconv_layers_0/kernel": (2, 2, 32, 1536),
    "batch_stats/decoder/conv_layers_1/mean": (192,),
    "params/roc_head/layers_2/kernel": (3, 3, 192, 3),
}


def test_golden_parameter_paths(sd15_leaves):
    for path, shape in GOLDEN.items():
        assert tuple(sd15_leaves[path].shape) == shape, path
    assert all(leaf.dtype == jnp.float32 for leaf in sd15_leaves.values())


def _f(shape):
    return np.zeros(shape, np.float32)


@pytest.mark.parametrize(
    ("query", "ref", "match"),
    [
        (_f((1, 96, 64, 3)), _f((1, 96, 64, 7)), "query_rgb: image side must be a positive mult"),
        (_f((1, 64, 64, 4)), _f((1, 64, 64, 7)), r"query_rgb: expected shape \(B, H, W, 3\)"),
        (_f((1, 64, 64, 3)), _f((1, 64, 64, 6)), r"ref_cond: expected shape \(B, H, W, 7\)"),
        (_f((2, 64, 64, 3)), _f((1, 64, 64, 7)), "ref_cond: expected batch and size"),
        (_f((1, 64, 64, 3)), _f((1, 128, 128, 7)), "ref_cond: expected batch and size"),
        (np.zeros((1, 64, 64, 3), np.uint8), _f((1, 64, 64, 7)), "query_rgb: expected a floating"),
        (_f((64, 64, 3)), _f((1, 64, 64, 7)), "query_rgb: expected shape"),
    ],
)
def test_bad_inputs_raise_before_tracing(query, ref, match):
    with pytest.raises(ValueError, match=match):
        check_inputs(query, ref)


def test_model_call_checks_inputs():
    model = One2Any(tiny())
    with pytest.raises(ValueError, match="query_rgb"):
        jax.eval_shape(
            lambda: model.init(
                jax.random.key(0), _f((1, 80, 64, 3)), _f((1, 80, 64, 7)), train=False
            )
        )


def test_invalid_configs_are_rejected():
    with pytest.raises(ConfigError, match="fusion_ldm_prior"):
        sd15(fusion_ldm_prior=(320, 640, 1280))
    with pytest.raises(ConfigError, match="roe_text_dim"):
        sd15(roe_text_dim=512)
    with pytest.raises(ConfigError, match="unknown model preset"):
        preset("sd21")


def test_from_official_reads_other_widths():
    cfg = ModelConfig.from_official(
        {
            "first_stage_config": {"embed_dim": 4, "ddconfig": {"ch": 64, "ch_mult": [1, 2, 2, 4]}},
            "unet_config": {
                "params": {"model_channels": 64, "num_head_channels": 16, "context_dim": 96}
            },
            "text_adapter": {"text_dim": 96, "pos_embed": {"max_len": 900}},
            "ov9d_encoder": {"ldm_prior": [64, 128, 512], "out_dim": 256},
            "one2any": {"embed_dim": 32},
            "decoder": {"num_filters": [16, 16, 16], "deconv_kernels": [4, 4, 4]},
        }
    )
    assert cfg.vae_ch_mult == (1, 2, 2, 4) and cfg.roe_pos_max_len == 900
    assert cfg.unet_heads(128) == (8, 16)
    assert cfg.decoder_deconv_kernels == (4, 4, 4)


@pytest.fixture(scope="module")
def tiny_run():
    """One compilation: eval call with intermediates, tracking split, train call."""
    cfg = tiny()
    model = One2Any(cfg)
    variables = host_init(cfg, seed=0)
    rng = np.random.default_rng(1)
    q = rng.uniform(size=(2, 64, 64, 3)).astype(np.float32)
    r = rng.uniform(size=(2, 64, 64, 7)).astype(np.float32)

    def run(v, q, r):
        full = model.apply(v, q, r, train=False, return_intermediates=True)
        tokens = model.apply(v, r, method=One2Any.encode_reference)
        split = model.apply(v, q, tokens, train=False, method=One2Any.predict_from_tokens)
        train, state = model.apply(v, q, r, train=True, mutable=["batch_stats"])
        return full, split, train, state

    return variables, jax.jit(run)(variables, q, r)


def test_host_init_matches_model_init_structure():
    cfg = tiny()
    abstract = jax.eval_shape(
        lambda: One2Any(cfg).init(
            jax.random.key(0), _f((1, 64, 64, 3)), _f((1, 64, 64, 7)), train=False
        )
    )
    host = host_init(cfg)
    assert jax.tree.structure(abstract) == jax.tree.structure(host)
    for a, h in zip(jax.tree.leaves(abstract), jax.tree.leaves(host), strict=True):
        assert a.shape == h.shape and a.dtype == h.dtype
    kernel = host["params"]["unet"]["input_blocks_1_0"]["in_layers_2"]["kernel"]
    assert np.abs(kernel).max() <= 1 / np.sqrt(3 * 3 * 32)


def test_tiny_forward_shapes_and_batch_stats_update(tiny_run):
    variables, (out, _, _, new_state) = tiny_run
    shapes = {k: v.shape for k, v in out.items()}
    assert shapes == {
        "pred_nocs": (2, 64, 64, 3),
        "pred_nocs_preclip": (2, 64, 64, 3),
        "vae_latents": (2, 8, 8, 4),
        "ref_tokens": (2, 4, 32),
        "unet_hier_0": (2, 8, 8, 32),
        "unet_hier_1": (2, 4, 4, 32),
        "unet_hier_2": (2, 2, 2, 32),
        "unet_hier_3": (2, 1, 1, 32),
        "fusion_concat": (2, 2, 2, 128),
        "fused_features": (2, 2, 2, 32),
        "decoder_out": (2, 64, 64, 16),
    }
    assert out["pred_nocs"].dtype == jnp.float32
    assert float(out["pred_nocs"].min()) >= 0.0 and float(out["pred_nocs"].max()) <= 1.0
    old = variables["batch_stats"]["decoder"]["conv_layers_1"]["mean"]
    new = new_state["batch_stats"]["decoder"]["conv_layers_1"]["mean"]
    assert not np.allclose(old, new)


def test_tracking_methods_equal_full_call(tiny_run):
    _, (full, split, train, _) = tiny_run
    np.testing.assert_allclose(split["pred_nocs"], full["pred_nocs"], rtol=0, atol=1e-6)
    # train=True normalises with batch statistics, so its output differs from eval.
    assert not np.allclose(train["pred_nocs_preclip"], full["pred_nocs_preclip"])


def test_unet_remat_wraps_every_block():
    cfg = tiny()
    x, ctx = _f((1, 8, 8, 4)), _f((1, 4, 32))
    params = jax.eval_shape(UNet(cfg).init, jax.random.key(0), x, ctx)

    def count(remat: bool) -> int:
        net = UNet(cfg.replace(remat=remat))
        jaxpr = jax.make_jaxpr(jax.grad(lambda p: net.apply(p, x, ctx)[0].sum()))(params)
        return len(re.findall(r"\b(?:checkpoint|remat2?)\[", str(jaxpr)))

    # 11 + 3 + 12 ResBlocks and 5 + 1 + 6 SpatialTransformers in the tiny UNet.
    assert count(False) == 0 and count(True) == 26 + 12


def test_remat_block_matches_no_remat_gradients():
    x = jax.random.normal(jax.random.key(3), (1, 4, 4, 32))
    emb = jax.random.normal(jax.random.key(4), (1, 128))
    params = ResBlock(64).init(jax.random.key(0), x, emb)

    def grads(cls):
        return jax.jit(jax.grad(lambda p, x: jnp.sum(cls(64).apply(p, x, emb) ** 2), (0, 1)))(
            params, x
        )

    for a, b in zip(
        jax.tree.leaves(grads(ResBlock)), jax.tree.leaves(grads(nn.remat(ResBlock))), strict=True
    ):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-5 * float(np.max(np.abs(a))))
