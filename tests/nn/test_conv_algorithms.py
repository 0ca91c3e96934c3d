"""The convolution algorithms of o2a_jax.nn.conv other than Winograd, against float64 numpy.

Protects: `conv_algorithm` picks each path by its documented rule at the One2Any shapes (the
VAE's stride-2 downsampling convs, the UNet's, the ROE's 7-channel stem, 1 x 1 convs: a matmul
unless strided or padded); the strided im2col in row blocks (several blocks, a last block with
spare rows, asymmetric padding, stride 3) computes the zero-padded correlation; the values and
gradients of conv2d_nhwc's paths are XLA's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.conv_reference import direct_correlation
from jax import lax

from o2a_jax.nn import conv as conv_module
from o2a_jax.nn.kernel_policy import ConvPolicy, CpuConvRules

RNG = np.random.default_rng(5)


def _rel_l2(got, want):
    got = np.asarray(got, np.float64)
    return float(np.linalg.norm(got - want) / np.linalg.norm(want))


def _algorithm(x_shape, k_shape, stride, pads):
    x, k = jax.ShapeDtypeStruct(x_shape, jnp.float32), jax.ShapeDtypeStruct(k_shape, jnp.float32)
    return conv_module.conv_algorithm(x, k, stride, pads)


VAE_DOWN = ((0, 1), (0, 1))
SAME = ((1, 1), (1, 1))


@pytest.mark.parametrize(
    ("x_shape", "k_shape", "stride", "pads", "want"),
    [
        ((4, 192, 192, 128), (3, 3, 128, 128), 2, VAE_DOWN, "strided_im2col"),  # VAE down_0
        ((2, 48, 48, 512), (3, 3, 512, 512), 2, VAE_DOWN, "strided_im2col"),  # VAE down_2
        ((1, 192, 192, 128), (3, 3, 128, 128), 2, VAE_DOWN, "xla"),  # batch 1: no gain
        ((4, 24, 24, 320), (3, 3, 320, 320), 2, SAME, "strided_im2col"),  # UNet 24 -> 12
        ((1, 24, 24, 320), (3, 3, 320, 320), 2, SAME, "im2col"),  # 144 output pixels
        ((4, 192, 192, 7), (7, 7, 7, 128), 2, ((3, 3), (3, 3)), "xla"),  # ROE stage 0: 7 in
        ((4, 192, 192, 192), (3, 3, 192, 3), 1, SAME, "xla"),  # ROC head 192 -> 3
        ((4, 192, 192, 192), (3, 3, 192, 192), 1, SAME, "winograd4"),
        ((4, 96, 96, 256), (1, 1, 256, 512), 1, ((0, 0), (0, 0)), "matmul"),  # 1 x 1
        ((4, 96, 96, 256), (1, 1, 256, 512), 2, ((0, 0), (0, 0)), "xla"),  # strided 1 x 1
        ((4, 96, 96, 256), (1, 1, 256, 512), 1, SAME, "xla"),  # padded 1 x 1
    ],
)
def test_conv_algorithm_follows_the_documented_rule(x_shape, k_shape, stride, pads, want):
    assert _algorithm(x_shape, k_shape, stride, pads) == want


ROW = 4 * 9 * 64  # patch bytes per output pixel (3 x 3, 64 channels, float32)


@pytest.mark.parametrize(
    ("size", "stride", "pads", "chunk_bytes", "plan"),
    [
        (23, 2, VAE_DOWN, 1, (1, 11)),  # 11 x 13 output; at least one row per block
        (23, 2, VAE_DOWN, 3 * 13 * ROW, (3, 4)),  # 3-row blocks over 11 rows: 1 spare
        (26, 2, SAME, 5 * 15 * ROW, (5, 3)),  # 13 x 15 output, 5-row blocks: 2 spare
        (20, 3, ((2, 0), (1, 2)), None, (7, 1)),  # stride 3, asymmetric padding, one block
    ],
)
def test_strided_im2col_matches_float64(size, stride, pads, chunk_bytes, plan):
    x = RNG.standard_normal((2, size, size + 3, 64)).astype(np.float32)
    k = RNG.standard_normal((3, 3, 64, 24)).astype(np.float32)
    ho, wo = conv_module.conv_output_size(x.shape, k.shape, stride, pads)
    assert conv_module.strided_row_blocks(ho, wo, 3, 64, chunk_bytes) == plan
    chunk = CpuConvRules().strided_chunk_bytes if chunk_bytes is None else chunk_bytes
    rules = CpuConvRules(
        winograd=False, im2col_max_rows=0, strided_im2col_min_batch=1, strided_chunk_bytes=chunk
    )
    policy = ConvPolicy("cpu_tuned", rules)
    assert conv_module.conv_algorithm(x, k, stride, pads, policy=policy) == "strided_im2col"
    got = jax.jit(lambda x, k: conv_module.conv2d_nhwc(x, k, stride, pads, policy=policy))(x, k)
    want = direct_correlation(x, k, stride, pads)
    assert got.shape == want.shape
    assert _rel_l2(got, want) < 1e-6


@pytest.mark.parametrize(
    ("x_shape", "k_shape", "stride", "pads", "algorithm"),
    [
        ((2, 33, 30, 64), (3, 3, 64, 16), 2, VAE_DOWN, "strided_im2col"),
        ((1, 41, 30, 64), (3, 3, 64, 16), 2, VAE_DOWN, "xla"),
        ((1, 9, 10, 64), (3, 3, 64, 16), 1, SAME, "im2col"),
        ((2, 12, 11, 48), (1, 1, 48, 40), 1, ((0, 0), (0, 0)), "matmul"),
    ],
)
def test_conv2d_nhwc_paths_match_xla_values_and_gradients(
    x_shape, k_shape, stride, pads, algorithm
):
    x = jnp.asarray(RNG.standard_normal(x_shape), jnp.float32)
    k = jnp.asarray(RNG.standard_normal(k_shape) / np.sqrt(np.prod(k_shape[:3])), jnp.float32)
    assert conv_module.conv_algorithm(x, k, stride, pads) == algorithm
    np.testing.assert_allclose(
        conv_module.conv2d_nhwc(x, k, stride, pads),
        direct_correlation(x, k, stride, pads),
        atol=2e-5,
    )
    ho, wo = conv_module.conv_output_size(x.shape, k.shape, stride, pads)
    cot = jnp.asarray(RNG.standard_normal((x.shape[0], ho, wo, k.shape[3])))

    def vjp(conv):
        _, pullback = jax.vjp(lambda x, k: conv(x, k, stride, pads), x, k)
        return pullback(cot)

    dx, dk = jax.jit(lambda: vjp(conv_module.conv2d_nhwc))()
    want_dx, want_dk = jax.jit(
        lambda: vjp(
            lambda x, k, s, p: lax.conv_general_dilated(
                x, k, (s, s), p, dimension_numbers=("NHWC", "HWIO", "NHWC")
            )
        )
    )()
    np.testing.assert_allclose(dx, want_dx, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(dk, want_dk, rtol=1e-4, atol=1e-4)
