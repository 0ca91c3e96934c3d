"""Out-major inference kernels (o2a_jax.inference.layout and the OHWI paths of nn.conv).

Protects: every conv algorithm (Winograd F(2)/F(4), im2col, strided im2col, 1 x 1 matmul, XLA)
computes the same correlation from an (O, kh, kw, Cin) kernel as from the (kh, kw, Cin, O) one,
against float64 numpy, with XLA's gradients; `conv_algorithm` picks the same path for both;
Linear reads an (out, in) kernel; `to_inference_layout` moves exactly the Conv2d / Linear
kernels, transposed, and `from_inference_layout` restores the tree bit for bit; malformed trees
raise errors naming the module; PoseEstimator holds the inference layout. (The model's outputs
in this layout are checked against the torch parity fixture in test_parity.py.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util
from helpers.conv_reference import direct_correlation
from jax import lax

from o2a_jax.inference.estimator import PoseEstimator
from o2a_jax.inference.layout import (
    from_inference_layout,
    out_major_modules,
    to_inference_layout,
)
from o2a_jax.models.config import tiny
from o2a_jax.models.one2any import One2Any
from o2a_jax.models.structure import host_init, model_structure
from o2a_jax.nn import conv as conv_module
from o2a_jax.nn.conv import INFERENCE_KERNELS, ConvTranspose2d, Linear

RNG = np.random.default_rng(11)
SAME = ((1, 1), (1, 1))
NONE = ((0, 0), (0, 0))


@pytest.mark.parametrize(
    ("x_shape", "k_shape", "stride", "pads", "algorithm", "atol"),
    [
        ((1, 48, 48, 64), (3, 3, 64, 72), 1, SAME, "winograd4", 1e-4),
        ((1, 20, 18, 64), (3, 3, 64, 64), 1, SAME, "winograd2", 3e-5),
        ((1, 9, 10, 64), (3, 3, 64, 16), 1, SAME, "im2col", 2e-5),
        ((2, 33, 30, 64), (3, 3, 64, 16), 2, ((0, 1), (0, 1)), "strided_im2col", 2e-5),
        ((2, 12, 11, 48), (1, 1, 48, 40), 1, NONE, "matmul", 2e-5),
        ((1, 41, 30, 64), (3, 3, 64, 16), 2, ((0, 1), (0, 1)), "xla", 2e-5),
        ((2, 40, 40, 7), (7, 7, 7, 24), 2, ((3, 3), (3, 3)), "xla", 2e-5),
    ],
)
def test_out_major_kernels_give_the_same_convolution_on_every_path(
    x_shape, k_shape, stride, pads, algorithm, atol
):
    x = jnp.asarray(RNG.standard_normal(x_shape), jnp.float32)
    k = jnp.asarray(RNG.standard_normal(k_shape) / np.sqrt(np.prod(k_shape[:3])), jnp.float32)
    k_ohwi = jnp.transpose(k, (3, 0, 1, 2))
    assert conv_module.conv_algorithm(x, k, stride, pads) == algorithm
    assert conv_module.conv_algorithm(x, k_ohwi, stride, pads, "OHWI") == algorithm
    want = direct_correlation(x, k, stride, pads)
    got = jax.jit(lambda x, k: conv_module.conv2d_nhwc(x, k, stride, pads, "OHWI"))(x, k_ohwi)
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, atol=atol)
    cot = jnp.asarray(RNG.standard_normal(want.shape), jnp.float32)

    def grads(conv, kernel):
        _, pullback = jax.vjp(conv, x, kernel)
        return pullback(cot)

    dx, dk = jax.jit(
        lambda: grads(lambda x, k: conv_module.conv2d_nhwc(x, k, stride, pads, "OHWI"), k_ohwi)
    )()
    want_dx, want_dk = jax.jit(
        lambda: grads(
            lambda x, k: lax.conv_general_dilated(
                x, k, (stride, stride), pads, dimension_numbers=("NHWC", "HWIO", "NHWC")
            ),
            k,
        )
    )()
    np.testing.assert_allclose(dx, want_dx, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(dk, jnp.transpose(want_dk, (3, 0, 1, 2)), rtol=1e-4, atol=1e-4)


def test_unknown_kernel_layout_is_rejected():
    with pytest.raises(ValueError, match="kernel layout: expected 'HWIO' or 'OHWI', got 'IOHW'"):
        conv_module.hwio_shape((3, 3, 4, 5), "IOHW")


def test_linear_reads_an_out_major_kernel():
    layer = Linear(6)
    x = RNG.standard_normal((2, 3, 5)).astype(np.float32)
    kernel = RNG.standard_normal((5, 6)).astype(np.float32)
    bias = RNG.standard_normal(6).astype(np.float32)
    want = x.astype(np.float64) @ kernel + bias
    got = layer.apply({"params": {"bias": bias}, INFERENCE_KERNELS: {"kernel": kernel.T}}, x)
    np.testing.assert_allclose(got, want, atol=1e-5)
    with pytest.raises(ValueError, match=r"inference_kernels/kernel: expected .* \(6, 5\), got"):
        layer.apply({"params": {"bias": bias}, INFERENCE_KERNELS: {"kernel": kernel}}, x)


@pytest.fixture(scope="module")
def tiny_variables():
    cfg = tiny()
    return cfg, host_init(cfg, seed=3)


def _flat(tree):
    return traverse_util.flatten_dict(tree, sep="/")


def test_to_inference_layout_moves_exactly_the_conv_and_linear_kernels(tiny_variables):
    cfg, variables = tiny_variables
    converted = to_inference_layout(variables, cfg)
    _, types = model_structure(cfg)
    moved = _flat(converted[INFERENCE_KERNELS])
    assert sorted(moved) == [f"{m}/kernel" for m in out_major_modules(cfg)]
    assert len(moved) == sum(t in (conv_module.Conv2d, Linear) for t in types.values()) > 100
    before, after = _flat(variables), _flat({k: v for k, v in converted.items()})
    for name, value in before.items():
        collection, rest = name.split("/", 1)
        if rest in moved:
            assert name not in after
            axes = (1, 0) if value.ndim == 2 else (3, 0, 1, 2)
            np.testing.assert_array_equal(moved[rest], np.transpose(value, axes))
        else:
            assert after[name] is value  # biases, norms, batch stats: the same array
    transposed_convs = [p for p, t in types.items() if t is ConvTranspose2d]
    assert transposed_convs and all(f"params/{p}/kernel" in after for p in transposed_convs)
    back = from_inference_layout(converted)
    assert jax.tree.structure(back) == jax.tree.structure(variables)
    for name, value in _flat(back).items():
        np.testing.assert_array_equal(value, before[name])


def test_malformed_trees_raise_errors_naming_the_module(tiny_variables):
    cfg, variables = tiny_variables
    converted = to_inference_layout(variables, cfg)
    with pytest.raises(ValueError, match="already in the inference layout"):
        to_inference_layout(converted, cfg)
    with pytest.raises(ValueError, match="no 'inference_kernels' collection"):
        from_inference_layout(variables)
    path = out_major_modules(cfg)[0]
    parts = path.split("/")
    broken = jax.tree.map(lambda a: a, variables)
    node = broken["params"]
    for p in parts:
        node = node[p]
    node["kernel"] = node["kernel"].T
    with pytest.raises(ValueError, match=f"'{path}' kernel has shape"):
        to_inference_layout(broken, cfg)
    del node["kernel"]
    with pytest.raises(ValueError, match=f"module '{path}' has no 'kernel'"):
        to_inference_layout(broken, cfg)


def test_pose_estimator_holds_the_inference_layout(tiny_variables):
    cfg, variables = tiny_variables
    estimator = PoseEstimator(One2Any(cfg), variables, crop_size=64)
    assert INFERENCE_KERNELS in estimator.variables
    assert all(isinstance(a, jax.Array) for a in jax.tree.leaves(estimator.variables))
    back = from_inference_layout(estimator.variables)
    for name, value in _flat(back).items():
        np.testing.assert_array_equal(value, _flat(variables)[name])
