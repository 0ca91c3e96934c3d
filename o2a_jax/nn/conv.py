"""Convolutions and Linear with PyTorch semantics, NHWC activations, Flax kernel layouts.

`Conv2d` mirrors `torch.nn.Conv2d` (symmetric integer padding, or explicit per-side padding such
as the VAE's (0, 1, 0, 1) pad before its stride-2 convs); `ConvTranspose2d` mirrors
`torch.nn.ConvTranspose2d` (padding, output_padding). Kernels are stored in Flax layout:
Conv2d `kernel` (kh, kw, in, out); ConvTranspose2d `kernel` (kh, kw, out, in) used with
`transpose_kernel=True`, which is the layout of the Flax "Convert PyTorch models" guide
(torch (in, out, kh, kw) transposed by (2, 3, 1, 0)); `Linear` `kernel` (in, out).

Inference layout: where a Conv2d / Linear finds a "kernel" in the INFERENCE_KERNELS collection
it uses that one, out-major: Conv2d (O, kh, kw, Cin) ("OHWI"), Linear (out, in); then every
matmul below contracts the kernel's minor axis, which XLA:CPU (YNNPACK) runs up to 2x faster
at few rows (o2a_jax.models.inference_layout: measurements, and the function that builds such
a tree). `conv2d_nhwc(..., layout="OHWI")` takes such kernels on every path below.

Speed on XLA:CPU: a k x k convolution with at most `IM2COL_MAX_ROWS` output pixels in the
whole batch (B * H' * W'; at 192 x 192 input the UNet's 6 x 6 and 3 x 3 levels, and its 12 x 12
level at batch 1) runs as an explicit im2col (k * k shifted slices concatenated on the channel
axis) followed by one matmul, which XLA:CPU executes 1.1-4x faster than its convolution kernel
at these shapes (few pixels, many channels: the cost is streaming the kernel). Larger float32
3 x 3 stride-1 convs with at least `WINOGRAD_MIN_CHANNELS` input and output channels run as
Winograd minimal filtering (o2a_jax.nn.winograd): F(4x4, 3x3) (4x fewer multiplies) from
`WINOGRAD_F4_MIN_ROWS` output pixels in the batch and `WINOGRAD_F4_MIN_SIDE` output rows and
columns, else F(2x2, 3x3) (2.25x fewer). A 1 x 1 stride-1 unpadded conv is one matmul over
the channel axis (as fast as XLA's convolution with Flax kernels: sd15 forward at batch 1 1495
vs 1503 ms; the form in which out-major kernels pay). Everything else uses
`lax.conv_general_dilated`.
Measured on the 2-core AMD EPYC (Zen 4) of this project (benchmarks/conv_algorithms.py, min
of 5 calls, with another job keeping ~1 core busy throughout, so times are roughly one core's
and vary by up to +-30% between runs), XLA convolution -> this module's choice:
  192 x 192, 128 -> 128 (VAE)   b1 113 -> 55 ms F(4)    b4  472 -> 297 ms F(4)
  96 x 96, 256 -> 256 (VAE)     b1 107 -> 51 ms F(4)    b4  436 -> 255 ms F(4)
  48 x 48, 512 -> 512 (VAE)     b1 111 -> 84 ms F(4)    b4  458 -> 207 ms F(4)
  24 x 24, 512 -> 512 (VAE)     b1  32 -> 21 ms F(2)    b4  111 ->  75 ms F(4)
  24 x 24, 320 -> 320 (UNet)    b1  11 ->  6 ms F(2)    b4   42 ->  20 ms F(4)
  12 x 12, 640 -> 640 (UNet)    b1  12 -> 12 ms im2col  b4   43 ->  38 ms F(2)
  192 x 192, 192 -> 192 (ROC)   b1 209 -> 137 ms F(4)   b4 1230 -> 545 ms F(4)
(Since chunks hold several whole images where one image fits, o2a_jax.nn.winograd, the batch-4
rows at 24 x 24 and 12 x 12 are faster: 24 x 24 x 512 29-35, 24 x 24 x 320 14, 12 x 12 x 640
18-20 ms, quiet machine.)
F(4) beat F(2) from 144 F(4) tiles on (below that its transformed kernel, 36 Cin O floats,
costs more than it saves: 12 x 12 x 640 at b4 81 vs 35 ms); Winograd lost on narrow convs
(192 x 192, 32 -> 32: 7.5 vs 9.4 ms; 3 -> 128 and 192 -> 3: 1.5-15x slower) and at 6 x 6.
Winograd sums different products in float32 (error bounds: winograd module docstring); with a
bfloat16 compute dtype it is not used, because rounding the transformed tiles to bf16 (with
F(2x2) alone) pushed the bf16 parity fixture's pred_nocs over its 1e-2 relative L2 bound
(1.04e-2; 0.94e-2 without).
Gradients of a Winograd conv are computed as those of XLA's convolution (a custom VJP): autodiff
through the Winograd transforms made forward + input gradient 2.4x slower than XLA's at
192 x 192 x 128 (547 vs 227 ms); with the custom VJP forward + both gradients take 520 vs
667 ms. (A custom VJP has no forward-mode rule: `jax.jvp` through such a conv raises.)
Strided k x k convs with at least STRIDED_IM2COL_MIN_CHANNELS inputs (the VAE's and UNet's
stride-2 downsampling) in a batch of at least STRIDED_IM2COL_MIN_BATCH images run as im2col in
blocks of whole output rows (`lax.map`), each block's patches (~STRIDED_CHUNK_BYTES = 2 MiB)
staying in cache for their matmul; XLA's strided convolution gets slower per image with the
batch. Measured (quiet 2-core EPYC, median of 9 alternated calls, XLA -> blocks), VAE shapes:
  192 -> 96, 128 ch   b1 32 -> 34 ms (so not at b1)  b2 83 -> 69   b4 191 -> 159   b8 254 -> 187
  96 -> 48, 256 ch    b1 22 -> 23                    b2 42 -> 41   b4 122 -> 102   b8 234 -> 218
  48 -> 24, 512 ch    b1 25 -> 26                    b2 53 -> 50   b4  90 ->  92   b8 209 -> 184
(the UNet's 24 -> 12 at b4: 15 ms both). Narrow convs measured no better as im2col (the VAE's
3 -> 128 conv_in: b4 24 vs 26 ms) or as one (Cin, 9 O) matmul plus shifted sums (the ROC
head's 192 -> 3: b4 51 vs 51 ms), so they stay with XLA.
`WINOGRAD = False` turns it off everywhere. These constants are read when a function is
traced: a function already jitted keeps the algorithms it was traced with.

Tried, not kept: precomputing the Winograd-domain kernels once per weight set (a variable
collection read by Conv2d, (m + 2)^2 separate (Cin, O) arrays). An in-process A/B of the sd15
forward gave batch 4 7701 -> 7004 ms, but side by side with torch (3-way alternation, 7 rounds)
b4 6833 -> 7004 and b1 2139 -> 2148 ms: no gain, for 1.2 GB more memory at b4. The kernel
transforms depend on the weights only, so XLA runs them beside other work on the second core.

Precision policy: inputs and kernels are cast to `dtype` (the compute dtype, e.g. bfloat16),
products accumulate in float32 and the output is float32 (bias added in float32). So only the
operands of convolutions / matmuls are rounded to `dtype`; activations stay float32.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from o2a_jax.nn.winograd import winograd_conv3x3

Padding = int | tuple[tuple[int, int], tuple[int, int]]
_DIMS = ("NHWC", "HWIO", "NHWC")
IM2COL_MAX_ROWS = 256
# Strided k x k convs with at least this many input channels and images in the batch and more
# than IM2COL_MAX_ROWS output pixels: im2col in blocks of whole output rows with about
# STRIDED_CHUNK_BYTES of patches each (module docstring: measurements).
STRIDED_IM2COL_MIN_CHANNELS = 64
STRIDED_IM2COL_MIN_BATCH = 2
STRIDED_CHUNK_BYTES = 2 << 20
# Winograd for float32 3 x 3 stride-1 convs (module docstring). WINOGRAD = False restores the
# im2col / XLA-convolution choice for every conv (read when a function is traced).
WINOGRAD = True
WINOGRAD_MIN_CHANNELS = 64
WINOGRAD_F4_MIN_ROWS = 2304  # B * H' * W' (144 F(4x4) tiles) ...
WINOGRAD_F4_MIN_SIDE = 12  # ... and min(H', W'), else F(2x2)
# Variable collection of out-major kernels for inference (o2a_jax.models.inference_layout):
# where a Conv2d / Linear finds its "kernel" there, it reads it as (O, kh, kw, Cin) / (out, in)
# instead of its "params" kernel, so every matmul contracts the kernel's minor axis.
INFERENCE_KERNELS = "inference_kernels"
# Flax kernel -> out-major kernel axes, by rank: Linear (in, out) -> (out, in); Conv2d
# (kh, kw, Cin, O) -> (O, kh, kw, Cin).
OUT_MAJOR_AXES = {2: (1, 0), 4: (3, 0, 1, 2)}


def torch_uniform_init(fan_in: int):
    """U(-1/sqrt(fan_in), 1/sqrt(fan_in)): torch's default Conv/Linear init (kaiming a=sqrt(5))."""
    bound = 1.0 / math.sqrt(max(fan_in, 1))

    def init(key: jax.Array, shape: tuple[int, ...], dtype: Any = jnp.float32) -> jax.Array:
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def _pairs(padding: Padding) -> tuple[tuple[int, int], tuple[int, int]]:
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
    STRIDED_CHUNK_BYTES, at least one row), balanced so the blocks cover H' with < R spare."""
    budget = STRIDED_CHUNK_BYTES if chunk_bytes is None else chunk_bytes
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
    STRIDED_CHUNK_BYTES), stay in cache for their matmul. Returns (B, H', W', O) float32."""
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
    gradients are those of XLA's convolution (`option`: the Winograd tile, or None). Autodiff
    through the Winograd transforms or a chunked loop of slices is not what training wants
    (module docstring: measurements)."""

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
    lambda x, k, stride, padding, layout, _: _strided_im2col_conv(
        x, k, stride, padding, layout=layout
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


def _winograd_tile(x: jax.Array, kernel: jax.Array, stride: int, ho: int, wo: int) -> int:
    """The Winograd tile (2 or 4) for this conv, or 0 for none (module docstring: the rule);
    `kernel` is HWIO-shaped (shape and dtype are read)."""
    k, cin, cout = kernel.shape[0], kernel.shape[2], kernel.shape[3]
    if not WINOGRAD or k != 3 or kernel.shape[1] != 3 or stride != 1:
        return 0
    if x.dtype != jnp.float32 or kernel.dtype != jnp.float32:
        return 0
    if x.shape[0] * ho * wo <= IM2COL_MAX_ROWS or min(cin, cout) < WINOGRAD_MIN_CHANNELS:
        return 0
    f4 = x.shape[0] * ho * wo >= WINOGRAD_F4_MIN_ROWS and min(ho, wo) >= WINOGRAD_F4_MIN_SIDE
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
) -> str:
    """The algorithm `conv2d_nhwc` runs for these arguments (shapes and dtypes only), in order:

    "winograd2" / "winograd4": float32 3 x 3 stride-1 with >= WINOGRAD_MIN_CHANNELS in and out
      and > IM2COL_MAX_ROWS output pixels (F(4x4) from WINOGRAD_F4_MIN_ROWS pixels and
      WINOGRAD_F4_MIN_SIDE per side);
    "im2col": k > 1 and at most IM2COL_MAX_ROWS output pixels (B * H' * W');
    "strided_im2col": k > 1, stride > 1, Cin >= STRIDED_IM2COL_MIN_CHANNELS and a batch of at
      least STRIDED_IM2COL_MIN_BATCH;
    "matmul": 1 x 1, stride 1, no padding (one dot over the channel axis);
    "xla": everything else.
    `kernel` is in `layout` ("HWIO" or "OHWI"); only its shape and dtype are read. Read from
    the module constants when called (so when a function is traced).
    """
    kernel = jax.ShapeDtypeStruct(hwio_shape(kernel.shape, layout), kernel.dtype)
    k, cin = kernel.shape[0], kernel.shape[2]
    ho, wo = conv_output_size(x.shape, kernel.shape, stride, padding)
    tile = _winograd_tile(x, kernel, stride, ho, wo)
    if tile:
        return f"winograd{tile}"
    if k == 1:
        unpadded = stride == 1 and not any(p for side in padding for p in side)
        return "matmul" if unpadded else "xla"
    if x.shape[0] * ho * wo <= IM2COL_MAX_ROWS:
        return "im2col"
    if stride > 1 and cin >= STRIDED_IM2COL_MIN_CHANNELS:
        return "strided_im2col" if x.shape[0] >= STRIDED_IM2COL_MIN_BATCH else "xla"
    return "xla"


def conv2d_nhwc(
    x: jax.Array,
    kernel: jax.Array,
    stride: int,
    padding: tuple[tuple[int, int], tuple[int, int]],
    layout: str = "HWIO",
) -> jax.Array:
    """Zero-padded cross-correlation, x (B, H, W, Cin) NHWC, kernel (k, k, Cin, O) HWIO or
    (O, k, k, Cin) OHWI (`layout`).

    Returns (B, H', W', O) float32 (products accumulated in float32), by the algorithm of
    `conv_algorithm` (module docstring: the measurements behind each rule). Gradients of the
    Winograd and strided-im2col paths are those of XLA's convolution.
    """
    pads = (tuple(padding[0]), tuple(padding[1]))
    algorithm = conv_algorithm(x, kernel, stride, pads, layout)
    if algorithm.startswith("winograd"):
        return _winograd_conv(x, kernel, 1, pads, layout, int(algorithm[-1]))
    if algorithm == "im2col":
        return _im2col_conv(x, kernel, stride, pads, layout)
    if algorithm == "strided_im2col":
        return _strided_conv(x, kernel, stride, pads, layout, None)
    if algorithm == "matmul":
        return _patch_matmul(x, kernel, layout)
    return _xla_conv(x, kernel, stride, pads, layout)


def _kernel(module: nn.Module, shape: tuple[int, ...], fan_in: int) -> tuple[jax.Array, bool]:
    """(kernel, out_major): `module`'s INFERENCE_KERNELS "kernel" (Flax `shape` transposed by
    OUT_MAJOR_AXES) where it has one, else its "params" kernel of `shape`."""
    if not module.has_variable(INFERENCE_KERNELS, "kernel"):
        init = torch_uniform_init(fan_in)
        return module.param("kernel", init, shape, module.param_dtype), False
    kernel = module.get_variable(INFERENCE_KERNELS, "kernel")
    expected = tuple(shape[a] for a in OUT_MAJOR_AXES[len(shape)])
    if tuple(kernel.shape) != expected:
        where = "/".join((INFERENCE_KERNELS, *module.path, "kernel"))
        raise ValueError(
            f"{where}: expected the out-major shape {expected}, got {tuple(kernel.shape)}"
        )
    return kernel, True


class Conv2d(nn.Module):
    """torch.nn.Conv2d on NHWC input: (B, H, W, Cin) -> (B, H', W', features).

    `padding` is an int (zero pad on every side, as torch's `padding=`) or explicit
    ((top, bottom), (left, right)) zero padding. Compute runs in `dtype`.
    """

    features: int
    kernel_size: int
    stride: int = 1
    padding: Padding = 0
    use_bias: bool = True
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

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
            _pairs(self.padding),
            layout,
        )
        if self.use_bias:
            bias = self.param(
                "bias", torch_uniform_init(fan_in), (self.features,), self.param_dtype
            )
            y = y + bias.astype(jnp.float32)
        return y


class ConvTranspose2d(nn.Module):
    """torch.nn.ConvTranspose2d on NHWC input.

    Output side = (side - 1) * stride - 2 * padding + kernel_size + output_padding, as in torch.
    """

    features: int
    kernel_size: int
    stride: int = 1
    padding: int = 0
    output_padding: int = 0
    use_bias: bool = True
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cin = x.shape[-1]
        k = self.kernel_size
        # torch's fan_in for ConvTranspose2d weight (in, out, kh, kw) is out * kh * kw.
        fan_in = self.features * k * k
        kernel = self.param(
            "kernel", torch_uniform_init(fan_in), (k, k, self.features, cin), self.param_dtype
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
        if self.use_bias:
            bias = self.param(
                "bias", torch_uniform_init(fan_in), (self.features,), self.param_dtype
            )
            y = y + bias.astype(jnp.float32)
        return y


class Linear(nn.Module):
    """torch.nn.Linear on the last axis: (..., in) -> (..., features); kernel (in, features)."""

    features: int
    use_bias: bool = True
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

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
        if self.use_bias:
            bias = self.param(
                "bias", torch_uniform_init(fan_in), (self.features,), self.param_dtype
            )
            y = y + bias.astype(jnp.float32)
        return y
