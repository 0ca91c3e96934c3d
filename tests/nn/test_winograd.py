"""Winograd F(2x2, 3x3) / F(4x4, 3x3) against float64 numpy direct correlation written here.

Bounds are relative L2 errors over the whole output. float32 rounds at 6e-8; a direct float32
convolution lands at 1-4e-7 on these shapes, F(2x2) at the same level, F(4x4) 2-6x higher (its
transforms have entries up to 8 and the transformed values are rounded once more), so the
bounds are 1e-6 (F(2)) and 4e-6 (F(4)). bfloat16 operands: the transformed tiles are rounded to
bf16 (2^-8 = 3.9e-3), not the raw inputs, so the bound vs the bf16-rounded reference is a few
times that rounding.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.reference_paths import FIXTURE_DIR
from jax import lax

from o2a_jax import compare
from o2a_jax.convert.formats import load_state_dict
from o2a_jax.convert.torch_layout import torch_state_dict_to_flax
from o2a_jax.models.config import ModelConfig
from o2a_jax.models.one2any import One2Any
from o2a_jax.nn import conv as conv_module
from o2a_jax.nn import winograd
from o2a_jax.nn.kernel_policy import ConvPolicy, CpuConvRules
from o2a_jax.nn.winograd import transform_matrices, winograd_conv3x3

RNG = np.random.default_rng(7)
F32_BOUND = {2: 1e-6, 4: 4e-6}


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
def test_transforms_compute_exact_1d_and_2d_correlation(tile):
    """y = A^T [(G g) . (B^T d)] is the correlation y_i = sum_k d_{i+k} g_k (float64)."""
    at, g, bt = transform_matrices(tile)
    n = tile + 2
    assert at.shape == (tile, n) and g.shape == (n, 3) and bt.shape == (n, n)
    d, w = RNG.standard_normal(n), RNG.standard_normal(3)
    want = np.array([d[i : i + 3] @ w for i in range(tile)])
    np.testing.assert_allclose(at @ ((g @ w) * (bt @ d)), want, rtol=1e-12, atol=1e-12)
    d2, w2 = RNG.standard_normal((n, n)), RNG.standard_normal((3, 3))
    want2 = np.array(
        [[np.sum(d2[i : i + 3, j : j + 3] * w2) for j in range(tile)] for i in range(tile)]
    )
    got2 = at @ ((g @ w2 @ g.T) * (bt @ d2 @ bt.T)) @ at.T
    np.testing.assert_allclose(got2, want2, rtol=1e-12, atol=1e-12)
    # B^T rows are integer vectors (the scale lives in G): the input transform is exact adds.
    np.testing.assert_array_equal(bt, np.round(bt))


def test_f2_matrices_are_the_hand_derived_ones():
    """Points 0, 1, -1, inf: m0 = (d0 - d2) g0, m1 = (d1 + d2)(g0 + g1 + g2) / 2,
    m2 = (d2 - d1)(g0 - g1 + g2) / 2, m3 = (d3 - d1) g2; y0 = m0 + m1 + m2, y1 = m1 - m2 + m3."""
    at, g, bt = transform_matrices(2)
    np.testing.assert_array_equal(at, [[1, 1, 1, 0], [0, 1, -1, 1]])
    np.testing.assert_array_equal(g, [[1, 0, 0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0, 0, 1]])
    np.testing.assert_array_equal(bt, [[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, -1, 0, 1]])


CASES = [
    # (B, H, W, Cin, O, padding, chunk_bytes): chunk_bytes 1 = one tile row per chunk.
    (1, 8, 8, 4, 5, ((1, 1), (1, 1)), 1 << 22),
    (3, 7, 9, 6, 4, ((1, 1), (1, 1)), 1),  # odd sizes, batch 3, several chunks per image
    (1, 1, 1, 3, 2, ((1, 1), (1, 1)), 1 << 22),  # 1 x 1 map
    (3, 2, 3, 5, 7, ((0, 2), (1, 0)), 1),  # tiny map, asymmetric padding
    (2, 11, 6, 8, 3, ((2, 0), (0, 1)), 1),
    (1, 3, 3, 4, 4, ((0, 0), (0, 0)), 1 << 22),  # no padding: one output pixel
    (2, 20, 18, 48, 40, ((1, 1), (1, 1)), 90000),  # realistic rounding; spare tile rows
]


@pytest.mark.parametrize("tile", [2, 4])
@pytest.mark.parametrize("case", CASES)
def test_float32_matches_float64_direct(case, tile):
    b, h, w, cin, cout, pads, chunk_bytes = case
    x = RNG.standard_normal((b, h, w, cin)).astype(np.float32)
    k = (RNG.standard_normal((3, 3, cin, cout)) / np.sqrt(9 * cin)).astype(np.float32)
    got = jax.jit(lambda x, k: winograd_conv3x3(x, k, pads, tile, chunk_bytes))(x, k)
    want = _direct(x, k, pads)
    assert got.dtype == jnp.float32 and got.shape == want.shape
    assert _rel_l2(got, want) <= F32_BOUND[tile]


@pytest.mark.parametrize("tile", [2, 4])
def test_gradients_match_xla_convolution(tile):
    pads = ((1, 0), (2, 1))
    x = RNG.standard_normal((2, 9, 7, 6)).astype(np.float32)
    k = (RNG.standard_normal((3, 3, 6, 5)) / 4).astype(np.float32)
    cot = RNG.standard_normal((2, 8, 8, 5)).astype(np.float32)

    def loss(fn):
        return jax.jit(jax.grad(lambda x, k: jnp.sum(fn(x, k) * cot), argnums=(0, 1)))

    ref = loss(
        lambda x, k: lax.conv_general_dilated(
            x, k, (1, 1), pads, dimension_numbers=("NHWC", "HWIO", "NHWC")
        )
    )(x, k)
    got = loss(lambda x, k: winograd_conv3x3(x, k, pads, tile, chunk_bytes=1))(x, k)
    for g, r in zip(got, ref, strict=True):
        assert g.shape == r.shape
        assert _rel_l2(g, np.asarray(r, np.float64)) <= 5 * F32_BOUND[tile]


@pytest.mark.parametrize("tile,bound", [(2, 1e-2), (4, 3e-2)])
def test_bfloat16_operands_stay_near_rounded_reference(tile, bound):
    """bf16 x and kernel; reference = float64 correlation of the same bf16-rounded values.
    (A direct bf16-operand conv would be ~1e-7 here; Winograd rounds the transformed tiles.)"""
    pads = ((1, 1), (1, 1))
    x = jnp.asarray(RNG.standard_normal((2, 12, 10, 32)), jnp.bfloat16)
    k = jnp.asarray(RNG.standard_normal((3, 3, 32, 16)) / 17, jnp.bfloat16)
    got = jax.jit(lambda x, k: winograd_conv3x3(x, k, pads, tile))(x, k)
    want = _direct(np.asarray(x, np.float32), np.asarray(k, np.float32), pads)
    assert got.dtype == jnp.float32
    err = _rel_l2(got, want)
    assert 1e-4 < err <= bound  # the bf16 rounding is visible and bounded


@pytest.mark.parametrize(
    "x_shape,k_shape,padding,tile,match",
    [
        ((8, 8, 4), (3, 3, 4, 2), ((1, 1), (1, 1)), 2, "x: expected"),
        ((1, 8, 8, 4), (5, 5, 4, 2), ((1, 1), (1, 1)), 2, "kernel: expected"),
        ((1, 8, 8, 4), (3, 3, 3, 2), ((1, 1), (1, 1)), 2, "kernel: Cin"),
        ((1, 8, 8, 4), (3, 3, 4, 2), ((1, -1), (1, 1)), 2, "padding: expected non-negative"),
        ((1, 8, 8, 4), (3, 3, 4, 2), (1, 1), 2, "padding: expected"),
        ((1, 1, 8, 4), (3, 3, 4, 2), ((0, 0), (1, 1)), 2, "smaller than the kernel"),
        ((1, 8, 8, 4), (3, 3, 4, 2), ((1, 1), (1, 1)), 3, "tile: expected"),
    ],
)
def test_bad_arguments_raise_before_tracing(x_shape, k_shape, padding, tile, match):
    with pytest.raises(ValueError, match=match):
        winograd_conv3x3(jnp.zeros(x_shape), jnp.zeros(k_shape), padding, tile)


@pytest.mark.parametrize(
    "x_shape,cout,stride,want,dtype",
    [
        ((1, 192, 192, 128), 128, 1, 4, jnp.float32),  # VAE 192 level: F(4x4)
        ((4, 96, 96, 256), 256, 1, 4, jnp.float32),
        ((1, 48, 48, 512), 512, 1, 4, jnp.float32),
        ((4, 24, 24, 320), 320, 1, 4, jnp.float32),
        ((1, 24, 24, 512), 512, 1, 2, jnp.float32),  # below winograd_f4_min_rows: F(2x2)
        ((4, 12, 12, 640), 640, 1, 2, jnp.float32),
        ((64, 6, 6, 640), 640, 1, 2, jnp.float32),  # below winograd_f4_min_side
        ((1, 12, 12, 640), 640, 1, 0, jnp.float32),  # 144 output pixels: im2col
        ((1, 192, 192, 192), 3, 1, 0, jnp.float32),  # 3 output channels: XLA's convolution
        ((1, 192, 192, 3), 128, 1, 0, jnp.float32),  # 3 input channels
        ((1, 192, 192, 32), 32, 1, 0, jnp.float32),  # below winograd_min_channels
        ((1, 192, 192, 128), 128, 2, 0, jnp.float32),  # stride 2
        ((1, 192, 192, 128), 128, 1, 0, jnp.bfloat16),  # bf16 compute: direct convolution
    ],
)
def test_conv2d_picks_winograd_by_the_documented_rule(x_shape, cout, stride, want, dtype):
    x = jax.ShapeDtypeStruct(x_shape, dtype)
    kernel = jax.ShapeDtypeStruct((3, 3, x_shape[3], cout), dtype)
    assert _winograd_tile(x, kernel, stride, ((1, 1), (1, 1)), CpuConvRules()) == want


def _winograd_tile(x, kernel, stride, pads, rules):
    """The Winograd tile (2, 4) `conv_algorithm` picks under "cpu_tuned" `rules`, 0 for none."""
    policy = ConvPolicy("cpu_tuned", rules)
    algorithm = conv_module.conv_algorithm(x, kernel, stride, pads, policy=policy)
    return int(algorithm[-1]) if algorithm.startswith("winograd") else 0


@pytest.mark.parametrize("enabled", [True, False])
def test_conv2d_switch_both_paths_match_float64(enabled):
    """conv2d_nhwc with Winograd on (forced for this small map) and off: same correlation."""
    rules = CpuConvRules(winograd=enabled, winograd_min_channels=1, winograd_f4_min_rows=10**6)
    policy = ConvPolicy("cpu_tuned", rules)
    pads = ((1, 1), (1, 1))
    x = RNG.standard_normal((2, 16, 17, 8)).astype(np.float32)
    k = (RNG.standard_normal((3, 3, 8, 6)) / 8).astype(np.float32)
    assert _winograd_tile(x, k, 1, pads, rules) == (2 if enabled else 0)
    got = jax.jit(lambda x, k: conv_module.conv2d_nhwc(x, k, 1, pads, policy=policy))(x, k)
    assert _rel_l2(got, _direct(x, k, pads)) <= F32_BOUND[2]


# tests/parity/test_parity.py bounds (~4-8x the fixture's float64-vs-float32 differences).
PARITY_BOUNDS = {
    "vae_latents": 2e-5,
    "unet_hier_0": 2e-4,
    "unet_hier_3": 2e-4,
    "fused_features": 5e-5,
    "decoder_out": 5e-5,
    "pred_nocs": 1e-4,
}


@pytest.mark.slow
def test_parity_fixture_holds_with_winograd_on_every_3x3_conv():
    """The torch fixture with F(4x4) forced on every 3 x 3 stride-1 conv above im2col's
    im2col_max_rows (the least accurate setting; the default rule uses it on fewer; forcing it
    on the 3 x 3 and 6 x 6 maps too cost 24 s more compilation). Own jit: compare.forward_fn
    is cached and the algorithm is chosen at trace time. Measured pred_nocs max-abs: 8.7e-6
    Winograd off, 8.8e-6 default rule, 9.8e-6 forced F(4x4), 7.8e-6 forced F(2x2)."""
    rules = CpuConvRules(winograd_min_channels=1, winograd_f4_min_rows=1, winograd_f4_min_side=1)
    config = ModelConfig.from_official(json.loads((FIXTURE_DIR / "config.json").read_text()))
    variables = torch_state_dict_to_flax(load_state_dict(FIXTURE_DIR / "state_dict.npz"), config)
    with np.load(FIXTURE_DIR / "inputs.npz") as f:
        query, ref_cond = compare.to_nhwc(f["query_rgb"]), compare.to_nhwc(f["ref_cond"])
    with np.load(FIXTURE_DIR / "outputs.npz") as f:
        reference = {k: compare.to_nhwc(f[k]) for k in PARITY_BOUNDS}
    model = One2Any(config, dtype=jnp.float32, conv_policy=ConvPolicy("cpu_tuned", rules))
    out = jax.jit(lambda v, q, r: model.apply(v, q, r, train=False, return_intermediates=True))(
        variables, query, ref_cond
    )
    for name, bound in PARITY_BOUNDS.items():
        err = float(np.max(np.abs(np.asarray(out[name], np.float64) - reference[name])))
        assert err <= bound, f"{name}: max abs {err:.3e} > {bound:.1e}"


def test_conv2d_winograd_path_uses_xla_convolution_gradients():
    """conv2d_nhwc's Winograd path: forward by Winograd, gradients from XLA's convolution
    (custom VJP), so they equal jax.grad of lax.conv_general_dilated."""
    rules = CpuConvRules(winograd_min_channels=1, im2col_max_rows=0)
    policy = ConvPolicy("cpu_tuned", rules)
    pads = ((1, 1), (0, 2))
    x = RNG.standard_normal((2, 10, 9, 6)).astype(np.float32)
    k = (RNG.standard_normal((3, 3, 6, 4)) / 4).astype(np.float32)
    cot = RNG.standard_normal((2, 10, 9, 4)).astype(np.float32)
    assert _winograd_tile(x, k, 1, pads, rules) == 2

    def grads(fn):
        return jax.jit(jax.grad(lambda x, k: jnp.sum(fn(x, k) * cot), argnums=(0, 1)))(x, k)

    got = grads(lambda x, k: conv_module.conv2d_nhwc(x, k, 1, pads, policy=policy))
    want = grads(
        lambda x, k: lax.conv_general_dilated(
            x, k, (1, 1), pads, dimension_numbers=("NHWC", "HWIO", "NHWC")
        )
    )
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)  # the same XLA computation
    y = jax.jit(lambda x, k: conv_module.conv2d_nhwc(x, k, 1, pads, policy=policy))(x, k)
    assert _rel_l2(y, _direct(x, k, pads)) <= F32_BOUND[2]


def test_default_chunks_hold_4_mib_or_twice_a_larger_transformed_kernel():
    """Hand-derived plans: a chunk of R tile rows holds 36 R tw Cin floats (F(4): n = 6)."""
    # 192 x 192, 128 -> 128: kernel 36 x 128 x 128 x 4 B = 2.36 MB < 4 MiB, so 4 MiB chunks:
    # 4 MiB / (36 x 48 x 128 x 4 B) = 4.7 -> 4 tile rows, 12 chunks per image.
    assert winograd.chunk_plan(192, 192, 128, 128, 4) == (4, 12, 1)
    # 192 x 192, 64 -> 64: 4 MiB / (36 x 48 x 64 x 4 B) = 9.5 -> 9 rows, 6 chunks, balanced to 8.
    assert winograd.chunk_plan(192, 192, 64, 64, 4) == (8, 6, 1)
    # 96 x 96, 256 -> 256: kernel 9.4 MB > 4 MiB: 2 x 9.4 MB / (36 x 24 x 256 x 4 B) = 21.3 rows
    # of 24 -> 2 chunks of 12.
    assert winograd.chunk_plan(96, 96, 256, 256, 4) == (12, 2, 1)
    # 48 x 48, 512 -> 512: kernel 37.7 MB, twice that over 36 x 12 x 512 x 4 B = 85 rows, more
    # than the 12 tile rows: one chunk per image (the kernel is read once per image).
    assert winograd.chunk_plan(48, 48, 512, 512, 4) == (12, 1, 1)
    # An explicit budget is used as given (1 byte: one tile row per chunk).
    assert winograd.chunk_plan(192, 192, 128, 128, 4, chunk_bytes=1) == (1, 48, 1)


def test_chunks_hold_several_whole_images_where_one_image_fits():
    """Hand-derived multi-image plans (batch b): K whole images per chunk, K | b, K images'
    transformed input within the budget and MULTI_IMAGE_BYTES (16 MiB)."""
    # 24 x 24, 512 -> 512, F(4): one image is 36 x 6 x 6 x 512 x 4 B = 2.65 MB; the budget is
    # 2 x 37.7 MB, the cap 16 MiB -> 6 images fit: K = 4 at b = 4, 3 at b = 3, 4 at b = 8.
    plans = [winograd.chunk_plan(24, 24, 512, 512, 4, batch=b) for b in (1, 2, 3, 4, 8)]
    assert plans == [(6, 1, 1), (6, 1, 2), (6, 1, 3), (6, 1, 4), (6, 1, 4)]
    # 12 x 12, 640 -> 640, F(2): one image 16 x 6 x 6 x 640 x 4 B = 1.47 MB -> 11 fit: b = 8 all.
    assert winograd.chunk_plan(12, 12, 640, 640, 2, batch=8) == (6, 1, 8)
    # 48 x 48, 512 -> 512: one image is 10.6 MB, two exceed the 16 MiB cap -> one per chunk.
    assert winograd.chunk_plan(48, 48, 512, 512, 4, batch=4) == (12, 1, 1)
    # Several chunks per image: never several images per chunk.
    assert winograd.chunk_plan(192, 192, 128, 128, 4, batch=4) == (4, 12, 1)
    # 7 is prime and 7 images of 24 x 24 x 320 (1.66 MB each) fit: one chunk.
    assert winograd.chunk_plan(24, 24, 320, 320, 4, batch=7) == (6, 1, 7)
    # 24 x 24 x 512 at b = 7: 7 images exceed 16 MiB and 7 is prime -> one image per chunk.
    assert winograd.chunk_plan(24, 24, 512, 512, 4, batch=7) == (6, 1, 1)


@pytest.mark.parametrize("tile", [2, 4])
def test_multi_image_chunks_match_xla_convolution(tile):
    """Chunks of 3, 4 and 5 whole images: each output image matches the float64 direct
    correlation of its own input within the float32 bound (a mixed-up image order fails)."""
    rng = np.random.default_rng(5)
    for batch in (3, 4, 5):
        x = rng.standard_normal((batch, 10, 14, 64)).astype(np.float32)
        k = (rng.standard_normal((3, 3, 64, 64)) * 0.1).astype(np.float32)
        rows, count, images = winograd.chunk_plan(10, 14, 64, 64, tile, batch=batch)
        assert (count, images) == (1, batch)
        got = np.asarray(winograd.winograd_conv3x3(x, k, ((1, 1), (1, 1)), tile=tile))
        want = _direct(x, k, ((1, 1), (1, 1)))
        assert got.shape == want.shape
        for i in range(batch):
            assert _rel_l2(got[i], want[i]) <= F32_BOUND[tile], (batch, i)
