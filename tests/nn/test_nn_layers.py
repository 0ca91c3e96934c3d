"""nn layers against float64 numpy written here (torch formulas) and hand-derived cases."""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.reference_paths import FIXTURE_DIR

from o2a_jax.nn.attention import geglu, multi_head_attention
from o2a_jax.nn.conv import Conv2d, ConvTranspose2d, Linear
from o2a_jax.nn.embedding import sinusoidal_position_table, timestep_embedding
from o2a_jax.nn.kernel_policy import ConvPolicy
from o2a_jax.nn.layers import ConvPolicyModule, Layers
from o2a_jax.nn.norm import BatchNorm, GroupNorm, LayerNorm
from o2a_jax.nn.resize import upsample_bilinear, upsample_nearest

RNG = np.random.default_rng(0)


def _x(*shape):
    return RNG.standard_normal(shape).astype(np.float32)


def _conv_ref(x, w, stride, pads):
    """x NHWC, w torch (O, I, kh, kw), pads ((t, b), (l, r)): direct float64 correlation."""
    x = np.pad(x.astype(np.float64), ((0, 0), pads[0], pads[1], (0, 0)))
    o, _, kh, kw = w.shape
    b, h, wd, _ = x.shape
    oh, ow = (h - kh) // stride + 1, (wd - kw) // stride + 1
    out = np.zeros((b, oh, ow, o))
    for i in range(oh):
        for j in range(ow):
            patch = x[:, i * stride : i * stride + kh, j * stride : j * stride + kw, :]
            out[:, i, j] = np.einsum("bhwc,ochw->bo", patch, w)
    return out


@pytest.mark.parametrize(
    ("k", "stride", "padding"),
    [(3, 1, 1), (3, 2, ((0, 1), (0, 1))), (7, 2, 3), (3, 4, 1), (1, 1, 0)],
)
def test_conv2d_matches_torch_correlation(k, stride, padding):
    x, w, b = _x(2, 9, 10, 3), _x(4, 3, k, k), _x(4)
    conv = Conv2d(4, k, stride=stride, padding=padding)
    params = {"params": {"kernel": w.transpose(2, 3, 1, 0), "bias": b}}
    pads = ((padding, padding), (padding, padding)) if isinstance(padding, int) else padding
    want = _conv_ref(x, w, stride, pads) + b
    np.testing.assert_allclose(conv.apply(params, x), want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(("k", "stride", "padding"), [(3, 1, 1), (3, 2, ((0, 1), (0, 1)))])
@pytest.mark.parametrize("size", [6, 24])
def test_conv2d_im2col_and_xla_paths_both_match_torch(size, k, stride, padding):
    """Small maps run as im2col + matmul, large ones through XLA's convolution
    (CpuConvRules.im2col_max_rows): both paths equal the float64 correlation."""
    from o2a_jax.nn.kernel_policy import CpuConvRules

    x, w, b = _x(2, size, size, 5), _x(3, 5, k, k), _x(3)
    pads = ((padding, padding), (padding, padding)) if isinstance(padding, int) else padding
    rows = 2 * ((size + sum(pads[0]) - k) // stride + 1) ** 2
    assert (rows <= CpuConvRules().im2col_max_rows) == (size == 6)
    conv = Conv2d(3, k, stride=stride, padding=padding)
    params = {"params": {"kernel": w.transpose(2, 3, 1, 0), "bias": b}}
    want = _conv_ref(x, w, stride, pads) + b
    np.testing.assert_allclose(conv.apply(params, x), want, rtol=1e-5, atol=1e-5)


def _deconv_ref(x, w, stride, padding, output_padding):
    """torch ConvTranspose2d: out[y*s + i - p] += x[y] w[c, o, i] (w (I, O, kh, kw))."""
    b, h, wd, _ = x.shape
    _, o, kh, kw = w.shape
    full_h, full_w = (h - 1) * stride + kh + output_padding, (wd - 1) * stride + kw + output_padding
    out = np.zeros((b, full_h, full_w, o))
    for yi in range(h):
        for xi in range(wd):
            out[:, yi * stride : yi * stride + kh, xi * stride : xi * stride + kw] += np.einsum(
                "bc,cohw->bhwo", x[:, yi, xi].astype(np.float64), w
            )
    return out[:, padding : full_h - padding, padding : full_w - padding]


@pytest.mark.parametrize(("k", "p", "op"), [(2, 0, 0), (4, 1, 0), (3, 1, 1)])
def test_conv_transpose2d_matches_torch(k, p, op):
    x, w = _x(1, 3, 4, 5), _x(5, 6, k, k)
    deconv = ConvTranspose2d(6, k, stride=2, padding=p, output_padding=op, use_bias=False)
    got = deconv.apply({"params": {"kernel": w.transpose(2, 3, 1, 0)}}, x)
    want = _deconv_ref(x, w, 2, p, op)
    assert got.shape == want.shape == (1, 2 * 3 - 2 * p + k - 2 + op, 2 * 4 - 2 * p + k - 2 + op, 6)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_linear_is_torch_linear():
    x, w, b = _x(2, 3, 5), _x(4, 5), _x(4)
    got = Linear(4).apply({"params": {"kernel": w.T, "bias": b}}, x)
    np.testing.assert_allclose(got, x.astype(np.float64) @ w.T + b, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("eps", [1e-6, 1e-5])
@pytest.mark.parametrize("shape", [(2, 3, 4, 64), (3, 5, 128)], ids=["nhwc", "tokens"])
def test_group_norm_matches_torch_formula(eps, shape):
    """Per (image, group) statistics over every position and the group's channels, float64."""
    x = _x(*shape) * 3 + 5
    c = shape[-1]
    g, b = _x(c), _x(c)
    got = GroupNorm(32, eps).apply({"params": {"scale": g, "bias": b}}, x)
    xg = x.astype(np.float64).reshape(*shape[:-1], 32, c // 32)
    axes = (*range(1, len(shape) - 1), len(shape))
    mean = xg.mean(axis=axes, keepdims=True)
    var = xg.var(axis=axes, keepdims=True)
    want = ((xg - mean) / np.sqrt(var + eps)).reshape(x.shape) * g + b
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="not divisible"):
        GroupNorm(32, eps).init(jax.random.key(0), _x(1, 2, 2, 48))


def test_layer_norm_matches_torch_formula():
    x, g, b = _x(2, 7, 16) + 3, _x(16), _x(16)
    got = LayerNorm(1e-5).apply({"params": {"scale": g, "bias": b}}, x)
    xd = x.astype(np.float64)
    want = (xd - xd.mean(-1, keepdims=True)) / np.sqrt(xd.var(-1, keepdims=True) + 1e-5) * g + b
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_batch_norm_eval_and_train_update_like_torch():
    x = _x(3, 4, 5, 6) * 2 + 1
    mean0, var0 = _x(6) * 0.1, np.abs(_x(6)) + 0.5
    g, b = _x(6), _x(6)
    variables = {"params": {"scale": g, "bias": b}, "batch_stats": {"mean": mean0, "var": var0}}
    bn = BatchNorm()
    got = bn.apply(variables, x, train=False)
    np.testing.assert_allclose(
        got, (x - mean0) / np.sqrt(var0 + 1e-5) * g + b, rtol=1e-5, atol=1e-5
    )
    got, state = bn.apply(variables, x, train=True, mutable=["batch_stats"])
    xd = x.astype(np.float64).reshape(-1, 6)
    m, v = xd.mean(0), xd.var(0)
    np.testing.assert_allclose(got, (x - m) / np.sqrt(v + 1e-5) * g + b, rtol=1e-5, atol=1e-5)
    n = xd.shape[0]
    np.testing.assert_allclose(state["batch_stats"]["mean"], 0.9 * mean0 + 0.1 * m, rtol=1e-5)
    np.testing.assert_allclose(
        state["batch_stats"]["var"], 0.9 * var0 + 0.1 * v * n / (n - 1), rtol=1e-5
    )


def test_multi_head_attention_splits_heads_on_channels():
    q, k, v = _x(2, 5, 12), _x(2, 7, 12), _x(2, 7, 12)
    got = multi_head_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), 3)
    want = np.zeros((2, 5, 12))
    for h in range(3):
        s = slice(4 * h, 4 * h + 4)
        logits = np.einsum("btd,bsd->bts", q[..., s], k[..., s]).astype(np.float64) / 2.0
        p = np.exp(logits - logits.max(-1, keepdims=True))
        want[..., s] = np.einsum("bts,bsd->btd", p / p.sum(-1, keepdims=True), v[..., s])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_geglu_value_then_exact_gelu_gate():
    x = _x(3, 8)
    erf = np.vectorize(math.erf)
    gate = x[:, 4:].astype(np.float64)
    want = x[:, :4] * gate * 0.5 * (1 + erf(gate / math.sqrt(2)))
    np.testing.assert_allclose(geglu(jnp.asarray(x)), want, rtol=1e-5, atol=1e-6)


def test_timestep_embedding_is_cos_then_sin():
    got = timestep_embedding(jnp.asarray([1.0, 7.0]), 6)
    freqs = np.exp(-math.log(10000) * np.arange(3) / 3)
    t = np.asarray([1.0, 7.0])[:, None]
    want = np.concatenate([np.cos(t * freqs), np.sin(t * freqs)], -1)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    assert timestep_embedding(jnp.asarray([1.0]), 5).shape == (1, 5)


def test_positional_table_formula_and_torch_buffer():
    pe = sinusoidal_position_table(50, 8)
    p, i = np.arange(50)[:, None], np.arange(4)[None]
    w = np.exp(2 * i * -math.log(10000.0) / 8)
    np.testing.assert_allclose(pe[:, 0::2], np.sin(p * w), atol=2e-6)
    np.testing.assert_allclose(pe[:, 1::2], np.cos(p * w), atol=2e-6)
    with np.load(FIXTURE_DIR / "state_dict.npz") as f:
        torch_pe = f["text_adapter.pos_embed.pe"][0]
    assert np.max(np.abs(sinusoidal_position_table(400, 64) - torch_pe)) < 1e-5


def test_upsample_nearest_repeats_pixels():
    x = np.arange(4, dtype=np.float32).reshape(1, 2, 2, 1)
    got = np.asarray(upsample_nearest(jnp.asarray(x)))[0, ..., 0]
    np.testing.assert_array_equal(got, [[0, 0, 1, 1], [0, 0, 1, 1], [2, 2, 3, 3], [2, 2, 3, 3]])


def test_upsample_bilinear_align_corners_false_hand_case():
    # torch: F.interpolate([[0, 4]], scale_factor=2, mode='linear') = [0, 1, 3, 4]
    x = np.asarray([0.0, 4.0], np.float32).reshape(1, 1, 2, 1)
    x = np.repeat(x, 2, axis=1)
    got = np.asarray(upsample_bilinear(jnp.asarray(x)))[0, 0, :, 0]
    np.testing.assert_allclose(got, [0.0, 1.0, 3.0, 4.0], atol=1e-6)


def test_upsample_bilinear_matches_separable_reference():
    x = _x(1, 3, 5, 2)

    def ref_axis(a, axis):
        n = a.shape[axis]
        src = np.clip((np.arange(2 * n) + 0.5) / 2 - 0.5, 0, None)
        i0 = np.floor(src).astype(int)
        i1 = np.minimum(i0 + 1, n - 1)
        lam = (src - i0).reshape([-1 if d == axis else 1 for d in range(a.ndim)])
        return np.take(a, i0, axis) * (1 - lam) + np.take(a, i1, axis) * lam

    want = ref_axis(ref_axis(x.astype(np.float64), 1), 2)
    got = upsample_bilinear(jnp.asarray(x))
    assert got.shape == (1, 6, 10, 2)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("factor", [2, 3, 4])
def test_upsample_bilinear_has_no_gather_and_its_gradient_no_scatter(factor):
    """The decoder's bilinear x2 runs on TPU: a gather lowers to a loop there and its gradient
    to a scatter-add, so the resize is static slices; values and the gradient (the transposed
    interpolation, built here as a float64 matrix) against numpy."""
    x = _x(2, 5, 7, 3)
    up = jax.jit(lambda a: upsample_bilinear(a, factor))
    text = jax.jit(jax.grad(lambda a: jnp.sum(upsample_bilinear(a, factor) ** 2))).lower(x)
    text = text.as_text() + up.lower(x).as_text()
    assert "gather" not in text and "scatter" not in text

    def matrix(n):  # (factor n, n): torch's align_corners=False taps
        src = np.clip((np.arange(factor * n) + 0.5) / factor - 0.5, 0, None)
        i0 = np.minimum(np.floor(src).astype(int), n - 1)
        i1 = np.minimum(i0 + 1, n - 1)
        m = np.zeros((factor * n, n))
        m[np.arange(factor * n), i0] += 1 - (src - i0)
        m[np.arange(factor * n), i1] += src - i0
        return m

    mh, mw = matrix(5), matrix(7)
    want = np.einsum("ph,qw,bhwc->bpqc", mh, mw, x.astype(np.float64))
    np.testing.assert_allclose(up(x), want, rtol=1e-5, atol=1e-5)  # float32 weights (1/3)
    grad = jax.grad(lambda a: jnp.sum(upsample_bilinear(a, factor) ** 2))(jnp.asarray(x))
    want_grad = np.einsum("ph,qw,bpqc->bhwc", mh, mw, 2 * want)
    np.testing.assert_allclose(grad, want_grad, rtol=1e-5, atol=1e-5)


def test_layer_factories_pass_the_modules_numerics_and_an_explicit_keyword_wins():
    policy = ConvPolicy("xla")
    L = Layers(jnp.bfloat16, jnp.float16, policy)
    conv = L.conv(4, 3, padding=1, name="c")
    assert (conv.features, conv.kernel_size, conv.padding, conv.name) == (4, 3, 1, "c")
    assert (conv.dtype, conv.param_dtype, conv.conv_policy) == (jnp.bfloat16, jnp.float16, policy)
    assert L.conv(3, 3, dtype=jnp.float32).dtype == jnp.float32  # a float32 head
    for layer in (L.linear(8), L.conv_transpose(8, 2)):
        assert (layer.dtype, layer.param_dtype) == (jnp.bfloat16, jnp.float16)
    norms = (L.group_norm(2, 1e-6), L.layer_norm(1e-5), L.batch_norm(axis_name="data"))
    assert all(n.param_dtype == jnp.float16 for n in norms)
    assert L.numerics == {"dtype": jnp.bfloat16, "param_dtype": jnp.float16, "conv_policy": policy}


def test_numerics_fields_are_keyword_only_and_reach_the_layers():
    class Block(ConvPolicyModule):
        features: int

        @nn.compact
        def __call__(self, x):
            return self.layers.conv(self.features, 1, name="proj")(x)

    block = Block(3, dtype=jnp.bfloat16, param_dtype=jnp.bfloat16)
    variables = block.init(jax.random.key(0), jnp.ones((1, 2, 2, 4), jnp.bfloat16))
    assert variables["params"]["proj"]["kernel"].dtype == jnp.bfloat16
    assert block.layers == Layers(jnp.bfloat16, jnp.bfloat16, ConvPolicy())
    keyword_only = {f.name for f in dataclasses.fields(Block) if f.kw_only}
    assert {"dtype", "param_dtype", "conv_policy"} <= keyword_only
    assert "features" not in keyword_only
