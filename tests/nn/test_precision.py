"""Precision policy: operands in `model.dtype`, activations in `model.activation_dtype`.

Protects: norms compute their statistics in float32 and return the input's dtype (a bf16 input
gives the float64 result rounded to bf16); Conv2d / Linear accumulate in float32 and return the
input activation's dtype; with bfloat16 activations the model keeps its intermediate maps in
bf16 while its outputs stay float32, and the official fixture's ROC map stays within 2e-2
relative L2 of torch's float32 (measured 1.43e-2; bf16 operands with float32 activations:
0.98e-2, tests/parity/test_parity.py); float32 activations are the default.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.reference_paths import FIXTURE_DIR

from o2a_jax import compare
from o2a_jax.convert.formats import load_state_dict
from o2a_jax.convert.torch_layout import torch_state_dict_to_flax
from o2a_jax.models.config import ModelConfig, tiny
from o2a_jax.nn.conv import Conv2d, Linear
from o2a_jax.nn.norm import GroupNorm, LayerNorm

RNG = np.random.default_rng(21)


def test_activations_default_to_float32():
    assert tiny().activation_dtype == "float32"
    assert tiny(dtype="bfloat16").activations == jnp.float32


def test_group_norm_statistics_in_float32_output_in_the_input_dtype():
    x64 = RNG.normal(3.0, 2.0, size=(2, 5, 6, 64))
    x = jnp.asarray(x64, jnp.bfloat16)
    norm = GroupNorm(32, 1e-6)
    params = norm.init(jax.random.PRNGKey(0), x)
    y = norm.apply(params, x)
    assert y.dtype == jnp.bfloat16
    xb = np.asarray(x, np.float64).reshape(2, 30, 32, 2)
    mean = xb.mean(axis=(1, 3), keepdims=True)
    var = ((xb - mean) ** 2).mean(axis=(1, 3), keepdims=True)
    want = ((xb - mean) / np.sqrt(var + 1e-6)).reshape(x64.shape)
    np.testing.assert_allclose(np.asarray(y, np.float64), want, rtol=8e-3, atol=8e-3)
    ln = LayerNorm(1e-5)
    assert ln.apply(ln.init(jax.random.PRNGKey(0), x), x).dtype == jnp.bfloat16


def test_conv_and_linear_accumulate_in_float32_and_keep_the_activation_dtype():
    x = jnp.asarray(RNG.standard_normal((1, 8, 8, 64)), jnp.bfloat16)
    conv = Conv2d(16, 3, padding=1, dtype=jnp.bfloat16)
    y = conv.apply(conv.init(jax.random.PRNGKey(0), x), x)
    assert y.dtype == jnp.bfloat16
    dense = Linear(8, dtype=jnp.bfloat16)
    xf = jnp.asarray(RNG.standard_normal((3, 64)), jnp.float32)
    params = dense.init(jax.random.PRNGKey(1), xf)
    out = dense.apply(params, xf)
    assert out.dtype == jnp.float32  # float32 activations stay float32 with bf16 operands
    k = np.asarray(jnp.asarray(params["params"]["kernel"], jnp.bfloat16), np.float64)
    xr = np.asarray(jnp.asarray(xf, jnp.bfloat16), np.float64)
    want = xr @ k + np.asarray(params["params"]["bias"], np.float64)
    np.testing.assert_allclose(np.asarray(out, np.float64), want, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_bfloat16_activations_on_the_official_fixture():
    config = ModelConfig.from_official(json.loads((FIXTURE_DIR / "config.json").read_text()))
    variables = torch_state_dict_to_flax(load_state_dict(FIXTURE_DIR / "state_dict.npz"), config)
    with np.load(FIXTURE_DIR / "inputs.npz") as f:
        query, ref_cond = compare.to_nhwc(f["query_rgb"]), compare.to_nhwc(f["ref_cond"])
    with np.load(FIXTURE_DIR / "outputs.npz") as f:
        reference = compare.to_nhwc(f["pred_nocs"])
    cfg = config.replace(dtype="bfloat16", activation_dtype="bfloat16")
    out = compare.forward_fn(cfg, "bfloat16")(variables, query, ref_cond)
    assert out["unet_hier_0"].dtype == jnp.bfloat16 and out["vae_latents"].dtype == jnp.bfloat16
    assert out["pred_nocs"].dtype == jnp.float32
    diff = np.asarray(out["pred_nocs"], np.float64) - reference
    assert np.linalg.norm(diff) / np.linalg.norm(reference) <= 2e-2
