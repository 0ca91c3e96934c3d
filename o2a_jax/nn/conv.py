"""Convolutions and Linear with PyTorch semantics, NHWC activations, Flax kernel layouts.

`Conv2d` mirrors `torch.nn.Conv2d` (symmetric integer padding, or explicit per-side padding such
as the VAE's (0, 1, 0, 1) pad before its stride-2 convs); `ConvTranspose2d` mirrors
`torch.nn.ConvTranspose2d` (padding, output_padding). Kernels are stored in Flax layout:
Conv2d `kernel` (kh, kw, in, out); ConvTranspose2d `kernel` (kh, kw, out, in) used with
`transpose_kernel=True`, which is the layout of the Flax "Convert PyTorch models" guide
(torch (in, out, kh, kw) transposed by (2, 3, 1, 0)); `Linear` `kernel` (in, out).

Algorithm: a `Conv2d` computes as its `ConvPolicy` says (o2a_jax.nn.kernel_policy). "xla" is
`lax.conv_general_dilated` for every conv, the vendor convolution of an accelerator.
"cpu_tuned" picks, per conv, the algorithm XLA:CPU runs fastest (`conv_algorithm` states the
rule, `CpuConvRules` its thresholds): Winograd F(2x2)/F(4x4) for wide float32 3 x 3 stride-1
convs (o2a_jax.nn.winograd), one im2col matmul for convs with few output pixels, im2col in
blocks of output rows (`lax.map`) for wide strided convs in a batch, one matmul for a 1 x 1
stride-1 unpadded conv, XLA's convolution otherwise. Gradients of the Winograd and blocked paths
are those of XLA's convolution (a custom VJP, so `jax.jvp` through them raises); Winograd is
float32 only (bf16 transformed tiles lose too much: winograd module docstring).
benchmarks/README.md has the measurements behind each rule.

Inference layout (CPU only): where a Conv2d / Linear finds a "kernel" in the INFERENCE_KERNELS
collection it uses that one, out-major: Conv2d (O, kh, kw, Cin) ("OHWI"), Linear (out, in), so
every matmul contracts the kernel's minor axis (o2a_jax.inference.layout).

Precision policy: inputs and kernels are cast to `dtype` (the compute dtype, e.g. bfloat16),
products accumulate in float32, the bias is added in float32, and the output takes the dtype of
the input activation (so activations stay in the dtype the model keeps them in,
`ModelConfig.activation_dtype`: float32 by default, where only operands are rounded).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from o2a_jax.nn.init import WeightInit
from o2a_jax.nn.kernel_policy import ConvPolicy, CpuConvRules
from o2a_jax.nn.winograd import winograd_conv3x3

Padding = int | tuple[tuple[int, int], tuple[int, int]]
_DIMS = ("NHWC", "HWIO", "NHWC")
# Variable collection of out-major kernels for inference (o2a_jax.inference.layout):
# where a Conv2d / Linear finds its "kernel" there, it reads it as (O, kh, kw, Cin) / (out, in)
# instead of its "params" kernel, so every matmul contracts the kernel's minor axis.
INFERENCE_KERNELS = "inference_kernels"
# Flax kernel -> out-major kernel axes, by rank: Linear (in, out) -> (out, in); Conv2d
# (kh, kw, Cin, O) -> (O, kh, kw, Cin).
OUT_MAJOR_AXES = {2: (1, 0), 4: (3, 0, 1, 2)}


def padding_pairs(padding: Padding) -> tuple[tuple[int, int], tuple[int, int]]:
    """`Conv2d.padding` (an int, or ((top, bottom), (left, right))) as explicit pairs."""
    if isinstance(padding, int):
        return ((padding, padding), (padding, padding))
    return (tuple(padding[0]), tuple(padding[1]))


def _patch_matmul(patches: jax.Array, kernel: jax.Array, layout: str) -> jax.Array:
    """patches (..., k * k * Cin), channels ordered (kh, kw, Cin), times the kernel flattened
    the same way: HWIO (k, k, Cin, O) as (k k Cin, O), OHWI (O, k, k, Cin) as (O, k k Cin)."""
    if layout == "OHWI":
        flat, contract = kernel.reshape(kernel.shape[0], -1), 1
    else:
        flat, contract = kernel.reshape(-1, kernel.shape[-1]), 0
    return lax.dot_general(
        patches,
        flat,
        (((patches.ndim - 1,), (contract,)), ((), ())),
        preferred_element_type=jnp.float32,
    )


def _patches(xp: jax.Array, k: int, stride: int, ho: int, wo: int) -> jax.Array:
    """im2col of an already padded xp (B, Hp, Wp, C): (B, ho, wo, k * k * C), channels ordered
    (kh, kw, C), the taps of the k x k windows of stride `stride` at the first ho x wo outputs."""
    b, _, _, c = xp.shape
    taps = [
        lax.slice(
            xp,
            (0, i, j, 0),
            (b, i + stride * (ho - 1) + 1, j + stride * (wo - 1) + 1, c),
            (1, stride, stride, 1),
        )
        for i in range(k)
        for j in range(k)
    ]
    return jnp.concatenate(taps, axis=-1)


def _im2col_conv(
    x: jax.Array,
    kernel: jax.Array,
    stride: int,
    padding: tuple[tuple[int, int], tuple[int, int]],
    layout: str = "HWIO",
) -> jax.Array:
    """Cross-correlation as im2col + matmul: x (B, H, W, Cin), kernel in `layout` -> float32.

    Patch channels are ordered (kh, kw, Cin), matching the kernel flattened by `_patch_matmul`.
    """
    k = hwio_shape(kernel.shape, layout)[0]
    xp = jnp.pad(x, ((0, 0), padding[0], padding[1], (0, 0)))
    ho, wo = (xp.shape[1] - k) // stride + 1, (xp.shape[2] - k) // stride + 1
    return _patch_matmul(_patches(xp, k, stride, ho, wo), kernel, layout)


def strided_row_blocks(
    ho: int, wo: int, k: int, cin: int, chunk_bytes: int | None = None
) -> tuple[int, int]:
    """(output rows per block R, blocks per image) of `_strided_im2col_conv`: R whole output
    rows of float32 patches (R * W' * k * k * Cin * 4 bytes) within `chunk_bytes` (default
    `CpuConvRules().strided_chunk_bytes`, at least one row), balanced so the blocks cover H'
    with < R spare."""
    budget = CpuConvRules().strided_chunk_bytes if chunk_bytes is None else chunk_bytes
    rows = max(1, min(ho, budget // (4 * wo * k * k * cin)))
    blocks = -(-ho // rows)
    return -(-ho // blocks), blocks


def _strided_im2col_conv(
    x: jax.Array,
    kernel: jax.Array,
    stride: int,
    padding: tuple[tuple[int, int], tuple[int, int]],
    chunk_bytes: int | None = None,
    layout: str = "HWIO",
) -> jax.Array:
    """`_im2col_conv` one block of output rows at a time (`lax.map` over (image, block)), so
    each block's patches, (rows * W', k * k * Cin) floats of about `chunk_bytes` (default
    `CpuConvRules().strided_chunk_bytes`), stay in cache for their matmul. Returns
    (B, H', W', O) float32."""
    k, _, cin, cout = hwio_shape(kernel.shape, layout)
    ho, wo = conv_output_size(x.shape, (k, k, cin, cout), stride, padding)
    rows, blocks = strided_row_blocks(ho, wo, k, cin, chunk_bytes)
    need_h = (blocks * rows - 1) * stride + k  # padded input rows the last block reads
    (pt, pb), (pl, pr) = padding
    pb_total = max(pb, need_h - x.shape[1] - pt)
    xp = jnp.pad(x, ((0, 0), (pt, pb_total), (pl, pr), (0, 0)))
    span = (rows - 1) * stride + k

    def block(index: jax.Array) -> jax.Array:
        image, start = index // blocks, (index % blocks) * rows * stride
        d = lax.dynamic_slice(xp, (image, start, 0, 0), (1, span, xp.shape[2], cin))
        patches = _patches(d, k, stride, rows, wo).reshape(rows * wo, k * k * cin)
        return _patch_matmul(patches, kernel, layout).reshape(rows, wo, cout)

    y = lax.map(block, jnp.arange(x.shape[0] * blocks))
    return y.reshape(x.shape[0], blocks * rows, wo, cout)[:, :ho]


def _xla_conv(
    x: jax.Array,
    kernel: jax.Array,
    stride: int,
    padding: tuple[tuple[int, int], tuple[int, int]],
    layout: str = "HWIO",
) -> jax.Array:
    """XLA's convolution (kernel in `layout`), float32 accumulation and output."""
    return lax.conv_general_dilated(
        x,
        kernel,
        window_strides=(stride, stride),
        padding=padding,
        dimension_numbers=("NHWC", layout, "NHWC"),
        preferred_element_type=jnp.float32,
    )


def _with_xla_conv_gradients(forward):
    """`forward(x, kernel, stride, padding, layout, option)` as a custom-VJP conv whose
    gradients are those of XLA's convolution (`option`: the Winograd tile, or the strided
    im2col's block bytes). Autodiff through the Winograd transforms or a chunked loop of slices
    is slower than XLA's own gradients (benchmarks/README.md)."""

    @functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4, 5))
    def conv(x, kernel, stride, padding, layout, option):
        return forward(x, kernel, stride, padding, layout, option)

    def conv_fwd(x, kernel, stride, padding, layout, option):
        return conv(x, kernel, stride, padding, layout, option), (x, kernel)

    def conv_bwd(stride, padding, layout, option, residuals, cotangent):
        x, kernel = residuals
        _, vjp = jax.vjp(lambda x, k: _xla_conv(x, k, stride, padding, layout), x, kernel)
        return vjp(cotangent)

    conv.defvjp(conv_fwd, conv_bwd)
    return conv


_winograd_conv = _with_xla_conv_gradients(
    lambda x, k, stride, padding, layout, tile: winograd_conv3x3(
        x, k, padding, tile=tile, kernel_layout=layout
    )
)
_strided_conv = _with_xla_conv_gradients(
    lambda x, k, stride, padding, layout, chunk_bytes: _strided_im2col_conv(
        x, k, stride, padding, chunk_bytes, layout=layout
    )
)


def hwio_shape(shape: tuple[int, ...], layout: str) -> tuple[int, int, int, int]:
    """A conv kernel's (kh, kw, Cin, O) from its shape in `layout` ("HWIO" or "OHWI")."""
    if layout == "OHWI":
        o, kh, kw, cin = shape
        return kh, kw, cin, o
    if layout != "HWIO":
        raise ValueError(f"kernel layout: expected 'HWIO' or 'OHWI', got {layout!r}")
    kh, kw, cin, o = shape
    return kh, kw, cin, o


def _winograd_tile(
    x: jax.Array, kernel: jax.Array, stride: int, ho: int, wo: int, rules: CpuConvRules
) -> int:
    """The Winograd tile (2 or 4) of the "cpu_tuned" rule for this conv, or 0 for none;
    `kernel` is HWIO-shaped (shape and dtype are read)."""
    k, cin, cout = kernel.shape[0], kernel.shape[2], kernel.shape[3]
    if not rules.winograd or k != 3 or kernel.shape[1] != 3 or stride != 1:
        return 0
    if x.dtype != jnp.float32 or kernel.dtype != jnp.float32:
        return 0
    rows = x.shape[0] * ho * wo
    if rows <= rules.im2col_max_rows or min(cin, cout) < rules.winograd_min_channels:
        return 0
    f4 = rows >= rules.winograd_f4_min_rows and min(ho, wo) >= rules.winograd_f4_min_side
    return 4 if f4 else 2


def conv_output_size(
    x_shape: tuple[int, ...],
    kernel_shape: tuple[int, ...],
    stride: int,
    padding: tuple[tuple[int, int], tuple[int, int]],
) -> tuple[int, int]:
    """(H', W') of a k x k conv of stride `stride` with explicit zero padding on (B, H, W, C)."""
    k = kernel_shape[0]
    h = x_shape[1] + sum(padding[0])
    w = x_shape[2] + sum(padding[1])
    return (h - k) // stride + 1, (w - k) // stride + 1


def conv_algorithm(
    x: jax.Array,
    kernel: jax.Array,
    stride: int,
    padding: tuple[tuple[int, int], tuple[int, int]],
    layout: str = "HWIO",
    policy: ConvPolicy | None = None,
) -> str:
    """The algorithm `conv2d_nhwc` runs for these arguments (shapes and dtypes only).

    `policy` (default `ConvPolicy()`, "auto") is resolved for the platform being compiled for
    (o2a_jax.nn.kernel_policy). "xla" runs "xla" for every conv. "cpu_tuned", with the
    thresholds `r = policy.cpu_rules`, in order:
    "winograd2" / "winograd4": float32 3 x 3 stride-1 with >= r.winograd_min_channels in and
      out and > r.im2col_max_rows output pixels (F(4x4) from r.winograd_f4_min_rows pixels and
      r.winograd_f4_min_side per side);
    "matmul": 1 x 1, stride 1, no padding (one dot over the channel axis); other 1 x 1: "xla";
    "im2col": k > 1 and at most r.im2col_max_rows output pixels (B * H' * W');
    "strided_im2col": k > 1, stride > 1, Cin >= r.strided_im2col_min_channels and a batch of
      at least r.strided_im2col_min_batch;
    "xla": everything else.
    `kernel` is in `layout` ("HWIO" or "OHWI"); only its shape and dtype are read.
    """
    policy = (ConvPolicy() if policy is None else policy).resolved()
    if policy.impl == "xla":
        return "xla"
    rules = policy.cpu_rules
    kernel = jax.ShapeDtypeStruct(hwio_shape(kernel.shape, layout), kernel.dtype)
    k, cin = kernel.shape[0], kernel.shape[2]
    ho, wo = conv_output_size(x.shape, kernel.shape, stride, padding)
    tile = _winograd_tile(x, kernel, stride, ho, wo, rules)
    if tile:
        return f"winograd{tile}"
    if k == 1:
        unpadded = stride == 1 and not any(p for side in padding for p in side)
        return "matmul" if unpadded else "xla"
    if x.shape[0] * ho * wo <= rules.im2col_max_rows:
        return "im2col"
    if stride > 1 and cin >= rules.strided_im2col_min_channels:
        return "strided_im2col" if x.shape[0] >= rules.strided_im2col_min_batch else "xla"
    return "xla"


def conv2d_nhwc(
    x: jax.Array,
    kernel: jax.Array,
    stride: int,
    padding: tuple[tuple[int, int], tuple[int, int]],
    layout: str = "HWIO",
    policy: ConvPolicy | None = None,
) -> jax.Array:
    """Zero-padded cross-correlation, x (B, H, W, Cin) NHWC, kernel (k, k, Cin, O) HWIO or
    (O, k, k, Cin) OHWI (`layout`).

    Returns (B, H', W', O) float32 (products accumulated in float32), by the algorithm
    `conv_algorithm` picks under `policy` (default "auto"). Gradients of the Winograd and
    strided-im2col paths are those of XLA's convolution.
    """
    pads = (tuple(padding[0]), tuple(padding[1]))
    policy = (ConvPolicy() if policy is None else policy).resolved()
    algorithm = conv_algorithm(x, kernel, stride, pads, layout, policy)
    if algorithm.startswith("winograd"):
        return _winograd_conv(x, kernel, 1, pads, layout, int(algorithm[-1]))
    if algorithm == "im2col":
        return _im2col_conv(x, kernel, stride, pads, layout)
    if algorithm == "strided_im2col":
        chunk = policy.cpu_rules.strided_chunk_bytes
        return _strided_conv(x, kernel, stride, pads, layout, chunk)
    if algorithm == "matmul":
        return _patch_matmul(x, kernel, layout)
    return _xla_conv(x, kernel, stride, pads, layout)


def _kernel(module: nn.Module, shape: tuple[int, ...], fan_in: int) -> tuple[jax.Array, bool]:
    """(kernel, out_major): `module`'s INFERENCE_KERNELS "kernel" (Flax `shape` transposed by
    OUT_MAJOR_AXES) where it has one, else its "params" kernel of `shape` (drawn by its
    `weight_init`)."""
    if not module.has_variable(INFERENCE_KERNELS, "kernel"):
        init = module.weight_init.kernel(fan_in)
        return module.param("kernel", init, shape, module.param_dtype), False
    kernel = module.get_variable(INFERENCE_KERNELS, "kernel")
    expected = tuple(shape[a] for a in OUT_MAJOR_AXES[len(shape)])
    if tuple(kernel.shape) != expected:
        where = "/".join((INFERENCE_KERNELS, *module.path, "kernel"))
        raise ValueError(
            f"{where}: expected the out-major shape {expected}, got {tuple(kernel.shape)}"
        )
    return kernel, True


class _Weighted(nn.Module):
    """A layer with a kernel and an optional bias: its keyword-only fields (compute `dtype`,
    storage `param_dtype`, the kernel / bias distribution, default torch's)."""

    _: dataclasses.KW_ONLY
    use_bias: bool = True
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    weight_init: WeightInit = WeightInit()


def _with_bias(module: _Weighted, y: jax.Array, fan_in: int) -> jax.Array:
    """`y` plus `module`'s "bias" (features,) parameter (drawn by its `weight_init`), added in
    float32, when `module.use_bias`; else `y`."""
    if not module.use_bias:
        return y
    init = module.weight_init.bias(fan_in)
    bias = module.param("bias", init, (module.features,), module.param_dtype)
    return y + bias.astype(jnp.float32)


class Conv2d(_Weighted):
    """torch.nn.Conv2d on NHWC input: (B, H, W, Cin) -> (B, H', W', features).

    `padding` is an int (zero pad on every side, as torch's `padding=`) or explicit
    ((top, bottom), (left, right)) zero padding. Compute runs in `dtype`, by the algorithm
    `conv_policy` picks (default "auto": resolved for the platform being compiled for).
    """

    features: int
    kernel_size: int
    stride: int = 1
    padding: Padding = 0
    conv_policy: ConvPolicy = ConvPolicy()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cin = x.shape[-1]
        k = self.kernel_size
        fan_in = cin * k * k
        kernel, out_major = _kernel(self, (k, k, cin, self.features), fan_in)
        layout = "OHWI" if out_major else "HWIO"
        y = conv2d_nhwc(
            x.astype(self.dtype),
            kernel.astype(self.dtype),
            self.stride,
            padding_pairs(self.padding),
            layout,
            self.conv_policy,
        )
        return _with_bias(self, y, fan_in).astype(x.dtype)


class ConvTranspose2d(_Weighted):
    """torch.nn.ConvTranspose2d on NHWC input.

    Output side = (side - 1) * stride - 2 * padding + kernel_size + output_padding, as in torch.
    """

    features: int
    kernel_size: int
    stride: int = 1
    padding: int = 0
    output_padding: int = 0

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cin = x.shape[-1]
        k = self.kernel_size
        # torch's fan_in for ConvTranspose2d weight (in, out, kh, kw) is out * kh * kw.
        fan_in = self.features * k * k
        kernel = self.param(
            "kernel", self.weight_init.kernel(fan_in), (k, k, self.features, cin), self.param_dtype
        )
        lo = k - 1 - self.padding
        hi = lo + self.output_padding
        y = lax.conv_transpose(
            x.astype(self.dtype),
            kernel.astype(self.dtype),
            strides=(self.stride, self.stride),
            padding=((lo, hi), (lo, hi)),
            dimension_numbers=_DIMS,
            transpose_kernel=True,
        )
        return _with_bias(self, y, fan_in).astype(x.dtype)


class Linear(_Weighted):
    """torch.nn.Linear on the last axis: (..., in) -> (..., features); kernel (in, features)."""

    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        fan_in = x.shape[-1]
        kernel, out_major = _kernel(self, (fan_in, self.features), fan_in)
        y = lax.dot_general(
            x.astype(self.dtype),
            kernel.astype(self.dtype),
            (((x.ndim - 1,), (1 if out_major else 0,)), ((), ())),
            preferred_element_type=jnp.float32,
        )
        return _with_bias(self, y, fan_in).astype(x.dtype)
