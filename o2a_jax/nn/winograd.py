"""Winograd minimal filtering F(m x m, 3 x 3) for 3 x 3, stride-1 convolutions, NHWC.

`winograd_conv3x3(x, kernel, padding, tile=m)` computes the same zero-padded cross-correlation
as `lax.conv_general_dilated` (x (B, H, W, Cin) NHWC, kernel (3, 3, Cin, O) HWIO) with fewer
multiplies: each m x m block of output pixels comes from one (m + 2) x (m + 2) input tile as

    Y = A^T [ (G g G^T) (.) (B^T d B) ] A        (Lavin & Gray 2015, eq. 8; (.) elementwise)

so the (m + 2)^2 elementwise products become (m + 2)^2 independent (tiles, Cin) x (Cin, O)
matmuls. Multiplies per output pixel: 9 Cin O direct, (m + 2)^2 / m^2 Cin O here: 4 Cin O for
F(2x2) (2.25x fewer), 2.25 Cin O for F(4x4) (4x fewer).

Transforms (derived in `transform_matrices` by Toom-Cook interpolation, exact rationals):
evaluate both polynomials at the points 0, +-1 (F(2)) or 0, +-1, 1/2, -2 (F(4)) and infinity,
multiply pointwise, interpolate; the correlation is the transpose of that linear convolution.
Each row of B^T is scaled to the smallest integer vector (the scale moves into G), so the input
transform is small-integer adds on the activations; every transform is written out as explicit
linear combinations of strided slices, which XLA fuses into elementwise loops.

Layout for XLA:CPU (this is a CPU algorithm: `ConvPolicy("cpu_tuned")`): the map is processed
in chunks of whole tile rows of one image (`lax.map`), each with about `chunk_bytes` of
transformed input (default: 4 MiB, or twice the transformed kernel's n * n * Cin * O floats
where the kernel alone is more than 4 MiB), so the transformed tiles and products stay in cache
while every chunk's matmuls read the transformed kernel once. Where one image's tiles fit the
budget (small maps), a chunk holds several whole images (at most MULTI_IMAGE_BYTES of
transformed input), so each matmul has more rows. The (m + 2)^2 matmuls are separate
`dot_general`s (a stacked batched dot costs one more copy). benchmarks/README.md has the
measurements behind each of these choices.

Precision (the policy of `o2a_jax.nn.conv`): x and kernel arrive in the compute dtype; both
transforms run in float32 and their results are rounded to the compute dtype (a no-op for
float32), the matmuls accumulate in float32 and the output is float32. Relative L2 errors in
float32 against XLA's convolution at the One2Any shapes (Cin 128-512; XLA's own error against
float64 is ~2-4e-7): F(2x2) 5-8e-7, F(4x4) 1.5-3e-6 (its transforms have entries up to 8).
With bfloat16 operands the transformed tiles are what is rounded to bf16, so the error against
the exact correlation of the bf16 inputs is ~4e-3 for F(2x2) and ~1.7e-2 for F(4x4), where a
direct bf16-operand convolution is exact up to float32 summation (tests/nn/test_winograd.py).

Everything is static-shape jnp/lax, hence jit-able and differentiable (the map is linear in x
and in kernel; autodiff gives the transposed transforms, run as the same chunked loop).
"""

from __future__ import annotations

import functools
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

TILES = (2, 4)
KERNEL_LAYOUTS = ("HWIO", "OHWI")
# Finite interpolation points (plus infinity). For F(4) the point 1/2 in place of Lavin & Gray's
# 2 gives a smaller float32 error at the same speed (benchmarks/README.md, "Figures behind
# library choices"); Barabasz et al. (2020) study such choices.
_POINTS = {2: (0, 1, -1), 4: (0, 1, -1, Fraction(1, 2), -2)}
CHUNK_BYTES = 4 << 20  # transformed input per chunk, unless the transformed kernel is larger:
KERNEL_REUSE = 2  # then this many times the transformed kernel's bytes
MULTI_IMAGE_BYTES = 16 << 20  # a chunk of several whole images holds at most this (or one image)


def _evaluation(points: tuple[int | Fraction, ...], k: int) -> list[list[Fraction]]:
    """(len(points) + 1, k): polynomial of k coefficients evaluated at points, then infinity."""
    rows = [[Fraction(p) ** j for j in range(k)] for p in points]
    return [*rows, [Fraction(0)] * (k - 1) + [Fraction(1)]]


def _inverse(a: list[list[Fraction]]) -> list[list[Fraction]]:
    """Exact Gauss-Jordan inverse of a square rational matrix."""
    n = len(a)
    aug = [[*row, *(Fraction(int(i == j)) for j in range(n))] for i, row in enumerate(a)]
    for c in range(n):
        piv = next(r for r in range(c, n) if aug[r][c] != 0)
        aug[c], aug[piv] = aug[piv], aug[c]
        aug[c] = [v / aug[c][c] for v in aug[c]]
        for r in range(n):
            if r != c and aug[r][c] != 0:
                f = aug[r][c]
                aug[r] = [v - f * w for v, w in zip(aug[r], aug[c], strict=True)]
    return [row[n:] for row in aug]


@functools.cache
def transform_matrices(tile: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A^T (m, n), G (n, 3), B^T (n, n)) for F(m x m, 3 x 3), m = `tile`, n = m + 2 (float64).

    Linear convolution of a (m coefficients) and g (3) is c = V^-1 [(E_m a) (.) (E_3 g)], with
    E_k the evaluation matrices and V = E_n. Correlation y_i = sum_k d_{i+k} g_k is its
    transpose in a: y = E_m^T [(E_3 g) (.) (V^-T d)]. So A^T = E_m^T, G = E_3, B^T = V^-T,
    then row t of B^T is divided by s_t and row t of G multiplied by s_t, with s_t the factor
    that makes that B^T row a coprime integer vector.
    """
    if tile not in _POINTS:
        raise ValueError(f"tile: expected one of {TILES}, got {tile!r}")
    points = _POINTS[tile]
    n = tile + 2
    at = [list(col) for col in zip(*_evaluation(points, tile), strict=True)]
    g = _evaluation(points, 3)
    inv = _inverse(_evaluation(points, n))
    bt = [list(col) for col in zip(*inv, strict=True)]
    for t in range(n):
        den = np.lcm.reduce([v.denominator for v in bt[t]])
        num = np.gcd.reduce([int(v * den) for v in bt[t]])
        scale = Fraction(int(den), int(num))
        bt[t] = [v * scale for v in bt[t]]
        g[t] = [v / scale for v in g[t]]
    as_f64 = lambda m: np.array([[float(v) for v in row] for row in m], np.float64)
    return as_f64(at), as_f64(g), as_f64(bt)


def _combine(matrix: np.ndarray, parts: list[jax.Array]) -> list[jax.Array]:
    """[sum_j matrix[i, j] * parts[j] for each row i], skipping zeros, no multiply for +-1."""
    out = []
    for row in matrix:
        acc = None
        for c, p in zip(row, parts, strict=True):
            if c == 0:
                continue
            term = p if abs(c) == 1 else float(abs(c)) * p
            if acc is None:
                acc = term if c > 0 else -term
            else:
                acc = acc + term if c > 0 else acc - term
        out.append(acc)
    return out


def _strided(x: jax.Array, axis: int, start: int, count: int, step: int) -> jax.Array:
    """x[..., start : start + step * (count - 1) + 1 : step, ...] along `axis`."""
    lo = [0] * x.ndim
    hi = list(x.shape)
    strides = [1] * x.ndim
    lo[axis], hi[axis], strides[axis] = start, start + step * (count - 1) + 1, step
    return lax.slice(x, lo, hi, strides)


def _check(x: jax.Array, kernel: jax.Array, padding, tile: int, layout: str = "HWIO"):
    """Validate the arguments before tracing; ((top, bottom, left, right), H', W')."""
    if getattr(x, "ndim", None) != 4:
        raise ValueError(f"x: expected (B, H, W, Cin), got shape {getattr(x, 'shape', None)}")
    if layout not in KERNEL_LAYOUTS:
        raise ValueError(f"kernel_layout: expected one of {KERNEL_LAYOUTS}, got {layout!r}")
    taps, cin_axis = ((1, 2), 3) if layout == "OHWI" else ((0, 1), 2)
    expected = "(O, 3, 3, Cin)" if layout == "OHWI" else "(3, 3, Cin, O)"
    shape = tuple(getattr(kernel, "shape", ()))
    if len(shape) != 4 or (shape[taps[0]], shape[taps[1]]) != (3, 3):
        raise ValueError(f"kernel: expected {expected} ({layout}), got {shape or None}")
    if shape[cin_axis] != x.shape[3]:
        raise ValueError(f"kernel: Cin {shape[cin_axis]} does not match x channels {x.shape[3]}")
    try:
        (pt, pb), (pl, pr) = padding
        pads = tuple(int(v) for v in (pt, pb, pl, pr))
    except (TypeError, ValueError):
        raise ValueError(
            f"padding: expected ((top, bottom), (left, right)), got {padding!r}"
        ) from None
    if min(pads) < 0:
        raise ValueError(f"padding: expected non-negative sizes, got {padding!r}")
    ho, wo = x.shape[1] + pads[0] + pads[1] - 2, x.shape[2] + pads[2] + pads[3] - 2
    if ho < 1 or wo < 1:
        raise ValueError(f"x: padded map {x.shape[1:3]} + {padding} is smaller than the kernel")
    if tile not in TILES:
        raise ValueError(f"tile: expected one of {TILES}, got {tile!r}")
    return pads, ho, wo


def _chunk_rows(th: int, tw: int, n: int, cin: int, budget_bytes: int) -> tuple[int, int]:
    """(tile rows per chunk R, chunk count) so one chunk's transformed input, n * n * R * tw * Cin
    float32 values, stays near `budget_bytes`; R balanced so the chunks cover th with < R spare."""
    r_max = max(1, min(th, budget_bytes // (4 * n * n * tw * cin)))
    count = -(-th // r_max)
    return -(-th // count), count


def chunk_plan(
    ho: int,
    wo: int,
    cin: int,
    cout: int,
    tile: int,
    chunk_bytes: int | None = None,
    batch: int = 1,
) -> tuple[int, int, int]:
    """(tile rows per chunk, chunks per image, images per chunk) for `batch` (ho, wo) output
    maps, Cin -> O, F(tile).

    chunk_bytes None: CHUNK_BYTES, or KERNEL_REUSE x the transformed kernel's bytes where the
    kernel alone is larger than CHUNK_BYTES (module docstring: measurements). Where one image's
    tiles fit the budget, a chunk holds the most whole images that divide `batch` and fit both
    the budget and MULTI_IMAGE_BYTES, so the transformed kernel is read once per chunk rather
    than once per image.
    """
    n = tile + 2
    if chunk_bytes is None:
        kernel_bytes = 4 * n * n * cin * cout
        chunk_bytes = KERNEL_REUSE * kernel_bytes if kernel_bytes > CHUNK_BYTES else CHUNK_BYTES
    th, tw = -(-ho // tile), -(-wo // tile)
    rows, count = _chunk_rows(th, tw, n, cin, chunk_bytes)
    images = 1
    if count == 1:
        per_image = 4 * n * n * th * tw * cin
        cap = max(min(chunk_bytes, MULTI_IMAGE_BYTES), per_image)
        images = max(k for k in range(1, batch + 1) if batch % k == 0 and k * per_image <= cap)
    return rows, count, images


def winograd_conv3x3(
    x: jax.Array,
    kernel: jax.Array,
    padding: tuple[tuple[int, int], tuple[int, int]],
    tile: int = 2,
    chunk_bytes: int | None = None,
    kernel_layout: str = "HWIO",
) -> jax.Array:
    """3 x 3 stride-1 cross-correlation by Winograd F(tile x tile, 3 x 3).

    Args:
      x: (B, H, W, Cin) NHWC, in the compute dtype (float32 or bfloat16).
      kernel: (3, 3, Cin, O) HWIO, or (O, 3, 3, Cin) with kernel_layout "OHWI" (then the
        transformed kernels and the matmuls are (O, Cin), contracted on their minor axis),
        same dtype as x (mixed dtypes use the wider one).
      padding: explicit zero padding ((top, bottom), (left, right)), non-negative.
      tile: output block side m, 2 or 4 (see the module docstring for accuracy).
      chunk_bytes: the map is processed in chunks of whole tile rows of one image (or of
        several whole images, where one fits), each with about this many bytes of transformed
        input; None: the rule of `chunk_plan` (module docstring: why).

    Returns:
      (B, H', W', O) float32, H' = H + top + bottom - 2, W' = W + left + right - 2; equal to
      `lax.conv_general_dilated(x, kernel, (1, 1), padding, ("NHWC", "HWIO", "NHWC"),
      preferred_element_type=float32)` up to rounding.
    """
    (pt, _, pl, _), ho, wo = _check(x, kernel, padding, tile, kernel_layout)
    out_major = kernel_layout == "OHWI"
    at, g, bt = transform_matrices(tile)
    m = tile
    b, h, w, cin = x.shape
    cout = kernel.shape[0] if out_major else kernel.shape[3]
    tw = -(-wo // m)
    rows, count, images = chunk_plan(ho, wo, cin, cout, tile, chunk_bytes, batch=b)
    cdtype = jnp.result_type(x.dtype, kernel.dtype)
    # Zero rows/columns beyond the true padding complete the last tiles and chunks; cropped.
    xp = jnp.pad(
        x.astype(jnp.float32),
        ((0, 0), (pt, rows * count * m + 2 - h - pt), (pl, tw * m + 2 - w - pl), (0, 0)),
    )
    u = _kernel_transform(kernel, g, out_major, cdtype)
    contract = 1 if out_major else 0

    def chunk(index: jax.Array) -> jax.Array:
        """Output of chunk `index`: images (index // count) * K .. + K - 1 (K = `images`),
        tile-row block index % count, as `_output_transform` lays it out."""
        start = ((index // count) * images, (index % count) * rows * m, 0, 0)
        d = lax.dynamic_slice(xp, start, (images, rows * m + 2, xp.shape[2], cin))
        v = _input_transform(d, bt, rows, tw, cdtype)
        # The n * n elementwise products of the tile transforms are (K R tw, Cin) x (Cin, O)
        # matmuls, as separate dots (one stacked batched dot measured slower: module docstring).
        prod = [
            lax.dot_general(
                vi, ui, (((1,), (contract,)), ((), ())), preferred_element_type=jnp.float32
            )
            for vi, ui in zip(v, u, strict=True)
        ]
        return _output_transform(prod, at, (images, rows, tw, cout))

    # (B / K * count, K, R, m, tw, m, O); K > 1 only where count == 1, so this is image order.
    y = lax.map(chunk, jnp.arange(b // images * count))
    y = y.reshape(b, count * rows * m, tw * m, cout)
    return y[:, :ho, :wo, :]


def _kernel_transform(kernel: jax.Array, g: np.ndarray, out_major: bool, cdtype) -> list:
    """U = G g G^T of the 3 x 3 `kernel`: u[t * n + s] is U[t, s], (Cin, O) (out-major OHWI
    kernels: (O, Cin)), in `cdtype`."""
    k32 = kernel.astype(jnp.float32)
    if out_major:
        k32 = k32.transpose(1, 2, 0, 3)  # (3, 3, O, Cin): a view XLA folds into the transform
    return [
        us.astype(cdtype)
        for r in _combine(g, [k32[i] for i in range(3)])
        for us in _combine(g, [r[j] for j in range(3)])
    ]


def _input_transform(d: jax.Array, bt: np.ndarray, rows: int, tw: int, cdtype) -> list:
    """V = B^T d B of every tile of one chunk's input rows `d` (K, rows * m + 2, >= tw * m + 2,
    Cin) float32: v[t * n + s] is V[t, s] for every tile, (K rows tw, Cin) in `cdtype`."""
    n = bt.shape[0]
    m = n - 2
    tiles, cin = d.shape[0] * rows * tw, d.shape[3]
    return [
        vs.reshape(tiles, cin).astype(cdtype)
        for r in _combine(bt, [_strided(d, 1, a, rows, m) for a in range(n)])
        for vs in _combine(bt, [_strided(r, 2, c, tw, m) for c in range(n)])
    ]


def _output_transform(prod: list, at: np.ndarray, shape: tuple[int, int, int, int]) -> jax.Array:
    """Y = A^T M A, M[t, s] = prod[t * n + s] as `shape` (K, R, tw, O) float32: the chunk's
    output, (K, R, m, tw, m, O) (image, tile row, row in block, tile column, column)."""
    m, n = at.shape
    cols = [
        _combine(at, [prod[t * n + s].reshape(shape) for t in range(n)]) for s in range(n)
    ]  # cols[s][i] = (A^T M)[i, s]
    y = [yj for i in range(m) for yj in _combine(at, [cols[s][i] for s in range(n)])]
    return jnp.stack(y).reshape(m, m, *shape).transpose(2, 3, 0, 4, 1, 5)
