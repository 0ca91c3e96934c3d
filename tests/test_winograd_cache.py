"""Precomputed Winograd kernels (the "winograd" collection) for inference with fixed weights.

Protects: the pre-transformed conv computes the same correlation as float64 numpy written here;
Conv2d reads the cached kernel (a zeroed cache changes the output, so the speed-up is not a
no-op) and falls back to the per-call transform for a tile that is not cached; gradients with a
cache present still reach `kernel`; `init` never creates the cache; `with_winograd_kernels` on
a model with Winograd-sized convs gives the same forward as the plain variables.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from o2a_jax.models.config import tiny
from o2a_jax.models.inference import winograd_plan, with_winograd_kernels
from o2a_jax.models.one2any import One2Any
from o2a_jax.models.structure import host_init
from o2a_jax.nn import conv as conv_module
from o2a_jax.nn.winograd import winograd_conv3x3, winograd_conv3x3_transformed, winograd_kernel

RNG = np.random.default_rng(11)


def _direct(x, k, pads):
    """float64 zero-padded cross-correlation: x (B, H, W, C), k (3, 3, C, O) HWIO."""
    x = np.pad(np.asarray(x, np.float64), ((0, 0), pads[0], pads[1], (0, 0)))
    k = np.asarray(k, np.float64)
    ho, wo = x.shape[1] - 2, x.shape[2] - 2
    return sum(
        np.einsum("bhwc,co->bhwo", x[:, i : i + ho, j : j + wo], k[i, j])
        for i in range(3)
        for j in range(3)
    )


def _rel_l2(got, want):
    got = np.asarray(got, np.float64)
    return float(np.linalg.norm(got - want) / np.linalg.norm(want))


@pytest.mark.parametrize("tile", [2, 4])
def test_pretransformed_conv_matches_float64_direct_and_the_per_call_transform(tile):
    x = RNG.standard_normal((2, 13, 10, 8)).astype(np.float32)
    k = RNG.standard_normal((3, 3, 8, 5)).astype(np.float32)
    pads = ((1, 1), (0, 2))
    u = winograd_kernel(jnp.asarray(k), tile)
    assert len(u) == (tile + 2) ** 2 and all(p.shape == (8, 5) for p in u)
    got = jax.jit(lambda x, u: winograd_conv3x3_transformed(x, u, pads, tile))(x, u)
    assert _rel_l2(got, _direct(x, k, pads)) < {2: 1e-6, 4: 4e-6}[tile]
    per_call = jax.jit(lambda x, k: winograd_conv3x3(x, k, pads, tile))(x, k)
    scale = float(np.abs(np.asarray(per_call)).max())
    np.testing.assert_allclose(np.asarray(got), np.asarray(per_call), rtol=0, atol=2e-6 * scale)


def test_pretransformed_conv_rejects_a_kernel_of_the_wrong_tile_or_shape():
    x = jnp.zeros((1, 8, 8, 4))
    u2 = winograd_kernel(jnp.zeros((3, 3, 4, 6)), 2)
    with pytest.raises(ValueError, match="transformed: expected 36 arrays"):
        winograd_conv3x3_transformed(x, u2, ((1, 1), (1, 1)), 4)
    mixed = list(u2[:-1]) + [jnp.zeros((4, 7))]
    with pytest.raises(ValueError, match="transformed: expected 16 arrays"):
        winograd_conv3x3_transformed(x, mixed, ((1, 1), (1, 1)), 2)
    with pytest.raises(ValueError, match="Cin 5 does not match x channels 4"):
        winograd_conv3x3_transformed(x, winograd_kernel(jnp.zeros((3, 3, 5, 6)), 2),
                                     ((1, 1), (1, 1)), 2)  # fmt: skip


def _conv_setup(batch):
    """A Winograd-sized Conv2d (F(2) at batch 1, F(4) at batch 4) and its plain variables."""
    conv = conv_module.Conv2d(64, 3, padding=1)
    x = jnp.asarray(RNG.standard_normal((batch, 24, 24, 64)), jnp.float32)
    variables = conv.init(jax.random.key(0), x)
    return conv, x, variables


def test_conv2d_uses_the_cached_kernel_and_falls_back_for_an_uncached_tile():
    conv, x1, variables = _conv_setup(1)
    assert conv_module.winograd_tile_for(x1, variables["params"]["kernel"], 1, ((1, 1),) * 2) == 2
    assert conv_module.WINOGRAD_COLLECTION not in variables  # init does not create the cache
    _, state = conv.apply(variables, x1, mutable=[conv_module.WINOGRAD_COLLECTION])
    cache = state[conv_module.WINOGRAD_COLLECTION]
    assert list(cache) == ["f2"] and len(cache["f2"]) == 16
    cached = {**variables, **state}
    want = _direct(x1, variables["params"]["kernel"], ((1, 1), (1, 1)))
    want = want + np.asarray(variables["params"]["bias"], np.float64)
    assert _rel_l2(conv.apply(cached, x1), want) < 1e-6
    # The cache is what is read: zeroed, the output is the bias alone.
    zeroed = {**variables, "winograd": {"f2": tuple(jnp.zeros_like(p) for p in cache["f2"])}}
    out = np.asarray(conv.apply(zeroed, x1))
    np.testing.assert_allclose(out, np.broadcast_to(variables["params"]["bias"], out.shape))
    # Batch 4 picks F(4), which is not cached: the per-call transform gives the right numbers.
    x4 = jnp.asarray(RNG.standard_normal((4, 24, 24, 64)), jnp.float32)
    assert conv_module.winograd_tile_for(x4, variables["params"]["kernel"], 1, ((1, 1),) * 2) == 4
    want4 = _direct(x4, variables["params"]["kernel"], ((1, 1), (1, 1)))
    want4 = want4 + np.asarray(variables["params"]["bias"], np.float64)
    assert _rel_l2(conv.apply(zeroed, x4), want4) < 4e-6


def test_gradients_with_a_cache_present_reach_the_kernel():
    conv, x, variables = _conv_setup(1)
    _, state = conv.apply(variables, x, mutable=[conv_module.WINOGRAD_COLLECTION])

    def loss(params, extra):
        return jnp.sum(conv.apply({"params": params, **extra}, x) ** 2)

    plain = jax.grad(loss)(variables["params"], {})
    cached = jax.grad(loss)(variables["params"], state)
    for name in ("kernel", "bias"):
        np.testing.assert_allclose(
            np.asarray(cached[name]), np.asarray(plain[name]), rtol=1e-5, atol=1e-4
        )
    assert float(jnp.abs(cached["kernel"]).max()) > 0


@pytest.fixture(scope="module")
def wide_tiny():
    """`tiny` with 64-wide VAE and UNet, so its 64 x 64 VAE convs run as Winograd."""
    cfg = tiny(vae_ch=64, unet_model_channels=64, fusion_ldm_prior=(64, 64, 128))
    return One2Any(cfg), host_init(cfg, seed=3, convert=jnp.asarray)


def test_with_winograd_kernels_gives_the_plain_forward(wide_tiny):
    model, variables = wide_tiny
    plan = winograd_plan(model, variables, [1, 4], 64)
    vae = ("vae", "encoder")
    # Batch 1: 64 x 64 convs F(4), 32 x 32 F(2); batch 4 adds F(4) at 32 x 32 (the documented
    # rule of o2a_jax.nn.conv: F(4) from 2304 output pixels in the batch and 12 per side).
    assert plan[(*vae, "down_0", "block_0", "conv1", "f4")] == 4
    assert plan[(*vae, "down_1", "block_0", "conv1", "f2")] == 2
    assert plan[(*vae, "down_1", "block_0", "conv1", "f4")] == 4
    prepared = with_winograd_kernels(model, variables, [2], 64)
    cache = traverse_util.flatten_dict(prepared["winograd"])
    assert cache and all(path[-1] in ("f2", "f4") for path in cache)
    params = traverse_util.flatten_dict(variables["params"])
    for path, parts in cache.items():
        want = winograd_kernel(params[(*path[:-1], "kernel")], int(path[-1][1:]))
        np.testing.assert_array_equal(np.asarray(parts[0]), np.asarray(want[0]))

    # Every cached conv is in the VAE (the UNet's maps are too small here), so its forward
    # checks them all at a fraction of the full model's compile time.
    assert {path[0] for path in cache} == {"vae"}
    q = jnp.asarray(RNG.uniform(size=(2, 64, 64, 3)), jnp.float32)
    encode = jax.jit(lambda v, q: model.apply(v, q, method=One2Any.encode_query))
    plain, fast = np.asarray(encode(variables, q)), np.asarray(encode(prepared, q))
    np.testing.assert_allclose(fast, plain, rtol=0, atol=1e-5 * float(np.abs(plain).max()))
    zeroed = {**prepared, "winograd": jax.tree.map(jnp.zeros_like, prepared["winograd"])}
    assert np.abs(np.asarray(encode(zeroed, q)) - plain).max() > 1e-2 * np.abs(plain).max()
