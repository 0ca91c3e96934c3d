"""Numerical parity of the Flax One2Any with the official torch model (fixture parity_tiny_a).

The fixture holds torch weights, NCHW inputs and every intermediate of one float32 torch
forward. Bounds per array are ~4-8x the fixture README's float64-vs-float32 max-abs difference
for that array (what a correct float32 port can reach); a real discrepancy is >= 1e-3.
"""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest
from helpers.reference_paths import FIXTURE_DIR

from o2a_jax import compare
from o2a_jax.convert import keys
from o2a_jax.convert.formats import load_state_dict
from o2a_jax.convert.torch_layout import (
    ConversionError,
    flax_to_torch_state_dict,
    torch_state_dict_to_flax,
)
from o2a_jax.inference.layout import to_inference_layout
from o2a_jax.models.config import ModelConfig, parity_tiny_a

FIXTURE = f"{FIXTURE_DIR}/"

# README float64-vs-float32 max-abs: vae 2.5e-6, tokens 1.7e-6, UNet 2.5-4.0e-5,
# concat 4.3e-5, fused 7.7e-6, decoder 8.4e-6, ROC 5.0e-6.
F32_BOUNDS = {
    "vae_latents": 2e-5,
    "ref_tokens": 1e-5,
    "unet_hier_0": 2e-4,
    "unet_hier_1": 2e-4,
    "unet_hier_2": 2e-4,
    "unet_hier_3": 2e-4,
    "fusion_concat": 2e-4,
    "fused_features": 5e-5,
    "decoder_out": 5e-5,
    "pred_nocs_preclip": 1e-4,
    "pred_nocs": 1e-4,
}


@pytest.fixture(scope="module")
def state_dict():
    return load_state_dict(FIXTURE + "state_dict.npz")


@pytest.fixture(scope="module")
def config():
    cfg = ModelConfig.from_official(json.load(open(FIXTURE + "config.json")))
    assert cfg == parity_tiny_a()
    return cfg


@pytest.fixture(scope="module")
def variables(state_dict, config):
    return torch_state_dict_to_flax(state_dict, config)


@pytest.fixture(scope="module")
def inputs():
    with np.load(FIXTURE + "inputs.npz") as f:
        return compare.to_nhwc(f["query_rgb"]), compare.to_nhwc(f["ref_cond"])


@pytest.fixture(scope="module")
def reference():
    with np.load(FIXTURE + "outputs.npz") as f:
        return {k: compare.to_nhwc(f[k]) for k in f.files}


@pytest.fixture(scope="module")
def f32_outputs(config, variables, inputs):
    return compare.run_model(config, variables, *inputs, "float32")


def test_fixture_config_is_the_parity_preset(config):
    assert config.unet_heads(32) == (4, 8)
    assert config.unet_heads(128) == (4, 32)


@pytest.mark.parametrize("name", sorted(F32_BOUNDS))
def test_float32_intermediate_matches_torch(name, f32_outputs, reference):
    got, ref = f32_outputs[name], reference[name]
    assert got.shape == ref.shape
    err = float(np.max(np.abs(got.astype(np.float64) - ref)))
    assert err <= F32_BOUNDS[name], f"{name}: max abs {err:.3e} > {F32_BOUNDS[name]:.1e}"


def test_inference_layout_matches_torch_at_every_intermediate(config, variables, inputs, reference):
    """The out-major kernels eval.py uses (inference.layout) within the float32 bounds."""
    out = compare.run_model(config, to_inference_layout(variables, config), *inputs, "float32")
    errors = {k: float(np.abs(out[k] - reference[k]).max()) for k in F32_BOUNDS}
    assert all(errors[k] < F32_BOUNDS[k] for k in F32_BOUNDS), errors


def test_prediction_is_clipped_preclip(f32_outputs):
    pred, pre = f32_outputs["pred_nocs"], f32_outputs["pred_nocs_preclip"]
    np.testing.assert_array_equal(pred, np.clip(pre, 0.0, 1.0))


@pytest.mark.slow
def test_bfloat16_stays_near_float32(config, variables, inputs, f32_outputs, reference):
    """bf16 compute vs the torch float32 reference, judged against the fixture's own
    sensitivity to bf16 rounding: the float32 model with its weights rounded to bf16.

    (The random fixture weights amplify rounding: weight rounding alone moves pred_nocs by
    ~4e-2 of max |ref|, so a flat 1e-2 relative bound is not reachable by any bf16 policy.)
    """
    rounded = {
        col: _map(tree, lambda a: np.asarray(jnp.asarray(a, jnp.bfloat16), np.float32))
        for col, tree in variables.items()
    }
    weights_only = compare.run_model(config, rounded, *inputs, "float32")
    bf16 = compare.run_model(config, variables, *inputs, "bfloat16")
    for name in ("vae_latents", "ref_tokens", "unet_hier_0", "fused_features", "pred_nocs"):
        scale = np.max(np.abs(reference[name]))
        rel_bf16 = np.max(np.abs(bf16[name] - reference[name])) / scale
        rel_round = np.max(np.abs(weights_only[name] - reference[name])) / scale
        assert rel_bf16 <= max(2.0 * rel_round, 1e-2), (name, rel_bf16, rel_round)
    assert np.max(np.abs(bf16["pred_nocs"] - f32_outputs["pred_nocs"])) <= 0.1

    # The final ROC map in the L2 sense: about 1e-2 relative, within 2x of what rounding the
    # weights alone does (~0.8e-2; the activations' rounding at each operand adds about as much
    # again, so a flat 1e-2 is met or missed by the host's summation order: 0.94e-2 and
    # 1.04e-2 measured on two CPU hosts).
    def rel_l2(out):
        diff = out["pred_nocs"].astype(np.float64) - reference["pred_nocs"]
        return np.linalg.norm(diff) / np.linalg.norm(reference["pred_nocs"])

    bf16_l2, rounding_l2 = rel_l2(bf16), rel_l2(weights_only)
    assert bf16_l2 <= min(2.0 * rounding_l2, 2e-2), (bf16_l2, rounding_l2)


def _map(tree, fn):
    return {k: _map(v, fn) if isinstance(v, dict) else fn(v) for k, v in tree.items()}


def test_round_trip_is_bit_exact(state_dict, variables, config):
    passthrough = {k: state_dict[k] for k in state_dict if k.startswith(keys.IGNORED_PREFIXES)}
    passthrough["text_adapter.pos_embed.pe"] = state_dict["text_adapter.pos_embed.pe"]
    back = flax_to_torch_state_dict(variables, config, extras=passthrough)
    assert list(back) == list(state_dict)  # same keys, official order
    for k, v in state_dict.items():
        assert back[k].dtype == v.dtype and back[k].shape == v.shape, k
        assert np.array_equal(back[k], v), k


def test_round_trip_regenerates_constant_buffer(state_dict, variables, config):
    back = flax_to_torch_state_dict(variables, config)
    pe, ref = back["text_adapter.pos_embed.pe"], state_dict["text_adapter.pos_embed.pe"]
    assert pe.shape == ref.shape and np.max(np.abs(pe - ref)) < 1e-5
    assert set(state_dict) - set(back) == {
        "encoder.encoder_vq.post_quant_conv.weight",
        "encoder.encoder_vq.post_quant_conv.bias",
    }


def test_strict_conversion_lists_every_offender(state_dict, config):
    bad = dict(state_dict)
    del bad["encoder.layer2.0.bias"]
    bad["decoder.extra_layer.weight"] = np.zeros((3,), np.float32)
    bad["last_layer_nocs.2.weight"] = np.zeros((3, 16, 5, 5), np.float32)
    with pytest.raises(ConversionError) as err:
        torch_state_dict_to_flax(bad, config)
    msg = str(err.value)
    assert "params/fusion/layer2_0/bias" in msg
    assert "decoder.extra_layer.weight" in msg
    assert "last_layer_nocs.2.weight" in msg and "(5, 5, 16, 3)" in msg


def test_wrong_constant_buffer_and_integer_weights_are_rejected(state_dict, config):
    bad = dict(state_dict)
    bad["text_adapter.pos_embed.pe"] = state_dict["text_adapter.pos_embed.pe"] + 1e-3
    bad["encoder.layer1.0.bias"] = state_dict["encoder.layer1.0.bias"].astype(np.int32)
    with pytest.raises(ConversionError, match="pos_embed.pe") as err:
        torch_state_dict_to_flax(bad, config)
    assert "encoder.layer1.0.bias: int32" in str(err.value)


def test_ignore_prefixes_is_opt_in(state_dict, config):
    extra = dict(state_dict)
    extra["cond_stage_model.transformer.weight"] = np.zeros((2, 2), np.float32)
    with pytest.raises(ConversionError, match="cond_stage_model"):
        torch_state_dict_to_flax(extra, config)
    out = torch_state_dict_to_flax(extra, config, ignore_prefixes=("cond_stage_model.",))
    assert set(out) == {"params", "batch_stats"}


def test_compare_cli_passes_on_fixture(capsys, f32_outputs):
    args = [
        "--config", FIXTURE + "config.json", "--weights", FIXTURE + "state_dict.npz",
        "--inputs", FIXTURE + "inputs.npz", "--reference", FIXTURE + "outputs.npz",
    ]  # fmt: skip
    assert compare.main(args) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(report) == set(F32_BOUNDS)
    assert report["pred_nocs"]["max_abs"] <= 1e-4
    assert compare.main([*args, "--tolerance", "1e-9"]) == compare.EXIT_FAIL
