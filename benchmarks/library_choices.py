"""The figures behind three library choices, each next to the alternative it was chosen over.

    python benchmarks/library_choices.py            # ~1-2 min on a 2-core CPU
    python benchmarks/library_choices.py --quick    # smaller sizes: a smoke run, not a figure

1. `nn.norm.GroupNorm` sums over the positions per channel, then over the group's channels.
   Against one reduction over the grouped (B, H, W, G, C/G) view, both jitted with the SiLU
   after them, at (4, 192, 192, 128), 32 groups, on the CPU: median wall time of `--repeats`
   calls, and the max-abs error of each against float64 numpy for inputs of mean 3, std 2.
2. `nn.winograd` F(4 x 4, 3 x 3) with the interpolation points (0, 1, -1, 1/2, -2) (kept)
   against Lavin & Gray's (0, 1, -1, 2, -2): float32 relative L2 error against a float64
   numpy correlation, 48 x 48, 256 -> 64 channels, normal inputs and kernels.
3. `geometry.ransac.DEFAULT_RELATIVE_THRESHOLD` (0.1 x the object size): median rotation
   error of the default RANSAC-Umeyama at thresholds 0.1, 0.05 and 0.03 over `--problems`
   problems: points on the surface of a 10 x 8 x 6 cm box at 0.8 m, 3 mm Gaussian noise per
   axis, 30 % of the targets replaced by outliers uniform within +-10 cm of the box centre.

Prints the three tables and the machine, then one JSON line.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time
from fractions import Fraction

import common
import jax
import jax.numpy as jnp
import numpy as np

from o2a_jax.geometry import ransac
from o2a_jax.geometry.pose import random_rotation, rotation_error_deg
from o2a_jax.nn import winograd
from o2a_jax.nn.norm import GroupNorm

EPS = 1e-5
LAVIN_GRAY_F4 = (0, 1, -1, 2, -2)


def group_norm_f64(x: np.ndarray, groups: int) -> np.ndarray:
    """torch GroupNorm (unit scale, zero bias) + SiLU in float64, NHWC."""
    b, h, w, c = x.shape
    xg = x.astype(np.float64).reshape(b, h * w, groups, c // groups)
    mean = xg.mean(axis=(1, 3), keepdims=True)
    var = ((xg - mean) ** 2).mean(axis=(1, 3), keepdims=True)
    y = ((xg - mean) / np.sqrt(var + EPS)).reshape(x.shape)
    return y / (1.0 + np.exp(-y))


def grouped_view_norm(x: jax.Array, groups: int) -> jax.Array:
    """The alternative: one reduction over the (B, H, W, G, C/G) view, then SiLU."""
    b, h, w, c = x.shape
    xg = x.reshape(b, h, w, groups, c // groups)
    mean = jnp.mean(xg, axis=(1, 2, 4), keepdims=True)
    var = jnp.mean(jnp.square(xg - mean), axis=(1, 2, 4), keepdims=True)
    return jax.nn.silu(((xg - mean) * jax.lax.rsqrt(var + EPS)).reshape(x.shape))


def median_ms(fn, *args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))  # compile
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def group_norm_rows(shape, groups: int, repeats: int) -> list[dict]:
    x = np.random.default_rng(0).normal(3.0, 2.0, shape).astype(np.float32)
    want = group_norm_f64(x, groups)
    module = GroupNorm(num_groups=groups, epsilon=EPS)
    variables = module.init(jax.random.key(0), x[:1])
    kept = jax.jit(lambda v: jax.nn.silu(module.apply(variables, v)))
    other = jax.jit(lambda v: grouped_view_norm(v, groups))
    rows = []
    for name, fn in (("per-channel sums, then groups (kept)", kept), ("grouped view", other)):
        err = float(np.abs(np.asarray(fn(x), np.float64) - want).max())
        rows.append({"variant": name, "ms": median_ms(fn, x, repeats=repeats), "max_abs": err})
    return rows


@contextlib.contextmanager
def f4_points(points):
    """`nn.winograd`'s F(4) interpolation points replaced for the duration (matrices rebuilt)."""
    kept = winograd._POINTS[4]
    winograd._POINTS[4] = tuple(Fraction(p) for p in points)
    winograd.transform_matrices.cache_clear()
    try:
        yield
    finally:
        winograd._POINTS[4] = kept
        winograd.transform_matrices.cache_clear()


def correlation_f64(x: np.ndarray, k: np.ndarray) -> np.ndarray:
    """'same' 3 x 3 cross-correlation, NHWC x HWIO, float64."""
    xp = np.pad(x.astype(np.float64), ((0, 0), (1, 1), (1, 1), (0, 0)))
    h, w = x.shape[1:3]
    out = np.zeros((*x.shape[:3], k.shape[-1]))
    for i in range(3):
        for j in range(3):
            out += xp[:, i : i + h, j : j + w] @ k[i, j].astype(np.float64)
    return out


def winograd_rows(size: int, cin: int, cout: int) -> list[dict]:
    rng = np.random.default_rng(1)
    x = rng.standard_normal((1, size, size, cin)).astype(np.float32)
    k = (rng.standard_normal((3, 3, cin, cout)) / np.sqrt(9 * cin)).astype(np.float32)
    want = correlation_f64(x, k)
    rows = []
    for name, points in (
        ("(0, 1, -1, 1/2, -2) (kept)", winograd._POINTS[4]),
        ("(0, 1, -1, 2, -2) Lavin & Gray", LAVIN_GRAY_F4),
    ):
        with f4_points(points):
            conv = jax.jit(lambda a, b: winograd.winograd_conv3x3(a, b, ((1, 1), (1, 1)), tile=4))
            got = np.asarray(conv(x, k), np.float64)
        rel = float(np.linalg.norm(got - want) / np.linalg.norm(want))
        rows.append({"points": name, "relative_l2": rel})
    return rows


def box_problem(rng: np.random.Generator, n: int):
    """(source (n, 3) object frame, target (n, 3) camera frame, true rotation), metres."""
    box = np.array([0.10, 0.08, 0.06])
    face = rng.integers(0, 3, n)
    source = rng.uniform(-0.5, 0.5, (n, 3))
    source[np.arange(n), face] = rng.choice([-0.5, 0.5], n)
    source *= box
    rot = random_rotation(rng)
    centre = np.array([0.0, 0.0, 0.8])
    target = source @ rot.T + centre + 0.003 * rng.normal(size=(n, 3))
    out = rng.permutation(n)[: int(0.3 * n)]
    target[out] = centre + rng.uniform(-0.10, 0.10, (len(out), 3))
    return source, target, rot


def threshold_rows(problems: int, points: int, thresholds) -> list[dict]:
    rng = np.random.default_rng(2)
    made = [box_problem(rng, points) for _ in range(problems)]
    source = np.stack([m[0] for m in made]).astype(np.float32)
    target = np.stack([m[1] for m in made]).astype(np.float32)
    rots = np.stack([m[2] for m in made])
    valid = np.ones(source.shape[:2], bool)
    rows = []
    for thr in thresholds:
        fit = ransac.batched_ransac_umeyama(
            jax.random.key(3), source, target, valid, inlier_threshold=thr
        )
        errors = [
            float(rotation_error_deg(np.asarray(fit.pose[b, :3, :3], np.float64), rots[b]))
            for b in range(problems)
        ]
        rows.append({"threshold": thr, "median_rotation_error_deg": float(np.median(errors))})
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="small sizes: a smoke run")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--problems", type=int, default=64)
    args = p.parse_args()
    gn_shape, wino, problems, n = (4, 192, 192, 128), (48, 256, 64), args.problems, 2000
    if args.quick:
        gn_shape, wino, problems, n, args.repeats = (1, 32, 32, 64), (16, 32, 16), 8, 500, 2

    gn = group_norm_rows(gn_shape, 32, args.repeats)
    print(f"GroupNorm + SiLU, {gn_shape}, 32 groups, median of {args.repeats} jitted calls")
    print(f"{'variant':<40}{'ms':>10}{'max abs vs f64':>16}")
    for r in gn:
        print(f"{r['variant']:<40}{r['ms']:>10.1f}{r['max_abs']:>16.2e}")

    wg = winograd_rows(*wino)
    size, cin, cout = wino
    print(f"\nWinograd F(4x4, 3x3), {size} x {size}, {cin} -> {cout} channels, float32")
    print(f"{'interpolation points':<40}{'rel. L2 vs f64':>16}")
    for r in wg:
        print(f"{r['points']:<40}{r['relative_l2']:>16.2e}")

    th = threshold_rows(problems, n, (0.1, 0.05, 0.03))
    print(f"\nRANSAC-Umeyama inlier threshold, {problems} problems of {n} points, 30 % outliers")
    print(f"{'threshold (x object size)':<40}{'median rot. err deg':>20}")
    for r in th:
        print(f"{r['threshold']:<40}{r['median_rotation_error_deg']:>20.3f}")

    machine = common.machine()
    print(f"\nmachine: {machine['cpu_model']} ({machine['cpu_count']} CPUs), jax "
          f"{machine['jax']}, {machine['device']}, load average {machine['load_avg']}")  # fmt: skip
    result = {
        "benchmark": "library_choices",
        "machine": machine,
        "quick": args.quick,
        "group_norm": {"shape": gn_shape, "rows": gn},
        "winograd_f4": {"size_cin_cout": wino, "rows": wg},
        "ransac_threshold": {"problems": problems, "points": n, "rows": th},
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
