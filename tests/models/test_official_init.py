"""Official head initialisation: fusion convs trunc_normal(std 0.02), decoder convs
normal(std 0.001), zero biases; every other layer torch's default uniform.

Protects: the modules carry those initialisers (`weight_inits`), `host_init` draws them (sample
moments against the stated distributions), the Flax initialisers draw the same distributions,
and the truncation is torch's absolute [-2, 2].
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from o2a_jax.models.config import tiny
from o2a_jax.models.structure import host_init, weight_inits
from o2a_jax.nn.conv import Conv2d, ConvTranspose2d
from o2a_jax.nn.init import DECODER_INIT, FUSION_INIT, WeightInit


def test_modules_carry_the_official_initialisers():
    inits = weight_inits(tiny())
    for path in ("fusion/layer1_0", "fusion/layer1_3", "fusion/layer2_0", "fusion/out_layer_0"):
        assert inits[path] == FUSION_INIT, path
    for path in ("decoder/deconv_layers_0", "decoder/deconv_layers_6", "decoder/conv_layers_0"):
        assert inits[path] == DECODER_INIT, path
    for path in ("roc_head/layers_0", "unet/input_blocks_0_0", "ref_encoder/cond_encoder_0/net_0"):
        assert inits[path] == WeightInit(), path


def test_host_init_draws_the_official_distributions():
    params = host_init(tiny(), seed=1)["params"]
    fusion = params["fusion"]["layer1_0"]
    assert np.std(fusion["kernel"]) == pytest.approx(0.02, rel=0.05)
    assert abs(np.mean(fusion["kernel"])) < 0.002
    np.testing.assert_array_equal(fusion["bias"], 0.0)
    dec = params["decoder"]
    assert np.std(dec["deconv_layers_0"]["kernel"]) == pytest.approx(0.001, rel=0.05)
    assert np.std(dec["conv_layers_0"]["kernel"]) == pytest.approx(0.001, rel=0.05)
    np.testing.assert_array_equal(dec["conv_layers_0"]["bias"], 0.0)
    # torch's default elsewhere: U(-b, b), b = 1 / sqrt(fan_in), std b / sqrt(3)
    k = params["unet"]["input_blocks_1_0"]["in_layers_2"]["kernel"]
    bound = 1.0 / math.sqrt(3 * 3 * k.shape[2])
    assert np.max(np.abs(k)) <= bound
    assert np.std(k) == pytest.approx(bound / math.sqrt(3), rel=0.05)


@pytest.mark.parametrize("module", [Conv2d, ConvTranspose2d])
@pytest.mark.parametrize(("init", "std"), [(FUSION_INIT, 0.02), (DECODER_INIT, 0.001)])
def test_flax_initialisers_draw_the_same_distributions(module, init, std):
    x = jnp.zeros((1, 8, 8, 64))
    layer = module(64, 3, weight_init=init)
    params = layer.init(jax.random.PRNGKey(3), x)["params"]
    assert float(jnp.std(params["kernel"])) == pytest.approx(std, rel=0.05)
    np.testing.assert_array_equal(params["bias"], 0.0)


def test_trunc_normal_bounds_are_torchs_absolute_two():
    wide = WeightInit("trunc_normal", 1.5)
    draw = wide.draw(np.random.default_rng(0), "kernel", (20000,), fan_in=1)
    assert np.max(np.abs(draw)) <= 2.0 and np.max(np.abs(draw)) > 1.9
    flax_draw = wide.kernel(1)(jax.random.PRNGKey(0), (20000,))
    assert float(jnp.max(jnp.abs(flax_draw))) <= 2.0 + 1e-6
    with pytest.raises(ValueError, match="std"):
        WeightInit("normal", 0.0)
