"""benchmarks/library_choices.py compares like with like: each alternative computes the same
function as the library code it is timed against (so only speed or rounding differs).

Protects: the grouped-view GroupNorm equals `nn.norm.GroupNorm` + SiLU and both equal the
float64 reference written in the benchmark (itself checked against a hand-derived case: a
constant group normalises to 0); Winograd F(4) with Lavin & Gray's points is still a correct
correlation and the library's points are restored afterwards; the RANSAC problems have 30 %
outliers and inliers on the box surface.
"""

import jax
import numpy as np
from helpers.benchmark_module import load_benchmark

from o2a_jax.nn import winograd
from o2a_jax.nn.norm import GroupNorm

bench = load_benchmark("library_choices")


def test_both_group_norms_compute_the_float64_reference():
    x = np.random.default_rng(0).normal(3.0, 2.0, (2, 6, 5, 16)).astype(np.float32)
    want = bench.group_norm_f64(x, 4)
    module = GroupNorm(num_groups=4, epsilon=bench.EPS)
    variables = module.init(jax.random.key(0), x)
    kept = np.asarray(jax.nn.silu(module.apply(variables, x)))
    np.testing.assert_allclose(kept, want, atol=2e-5)
    np.testing.assert_allclose(np.asarray(bench.grouped_view_norm(x, 4)), want, atol=2e-5)
    constant = np.full((1, 2, 2, 4), 7.0)
    np.testing.assert_allclose(bench.group_norm_f64(constant, 2), 0.0, atol=1e-12)  # silu(0)


def test_lavin_gray_points_still_correlate_and_the_library_points_come_back():
    rng = np.random.default_rng(1)
    x = rng.standard_normal((1, 8, 8, 4)).astype(np.float32)
    k = rng.standard_normal((3, 3, 4, 3)).astype(np.float32)
    kept = [m.copy() for m in winograd.transform_matrices(4)]
    with bench.f4_points(bench.LAVIN_GRAY_F4):
        assert winograd._POINTS[4] == bench.LAVIN_GRAY_F4
        got = np.asarray(winograd.winograd_conv3x3(x, k, ((1, 1), (1, 1)), tile=4))
    np.testing.assert_allclose(got, bench.correlation_f64(x, k), atol=1e-4)
    for before, after in zip(kept, winograd.transform_matrices(4), strict=True):
        np.testing.assert_array_equal(before, after)


def test_ransac_problem_has_thirty_percent_outliers_and_surface_inliers():
    source, target, rot = bench.box_problem(np.random.default_rng(2), 1000)
    on_face = np.isclose(np.abs(source) / np.array([0.05, 0.04, 0.03]), 1.0).any(axis=1)
    assert on_face.all()
    residual = np.linalg.norm(target - source @ rot.T - np.array([0.0, 0.0, 0.8]), axis=1)
    far = float(np.mean(residual > 0.02))  # 3 mm noise per axis: an inlier is never 2 cm off
    assert 0.28 <= far <= 0.30  # 300 outliers, a few of which land near their true point
