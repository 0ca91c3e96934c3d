"""Pose solver benchmark: jitted batched RANSAC-Umeyama vs a per-sample numpy loop.

Problem (as in benchmarks/torch_baseline.md, "Pose solver"): N correspondences, source =
points on the surface of a 0.16 x 0.10 x 0.06 m box (object frame, metres), target = R source + t
(t = (0.03, -0.02, 0.70) m, random R) plus 2 mm Gaussian noise, 10 % of the targets replaced by
outliers uniform within +-0.15 m of the object centre; a different problem per sample.

Both implementations run the same algorithm on the same hypotheses (the numpy loop receives the
sampled indices the JAX solver draws from the same keys): 100 five-point Umeyama fits, inliers at
0.1 x the largest source extent, best by inlier count (ties by residual), three refit rounds. The
numpy loop is float64, the JAX solver float32. The official PyTorch-era solver (numpy, float64,
measured on this machine class) took 15.6 ms per solve.

Usage: python benchmarks/pose_solver.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import time

import common
import jax
import jax.numpy as jnp
import numpy as np

from o2a_jax.geometry import ransac
from o2a_jax.geometry.pose import rotation_error_deg, rotation_matrix

OFFICIAL_MS = 15.6  # torch_baseline.md, median of 20 solves
BOX = np.array([0.16, 0.10, 0.06])


def make_problem(rng, n):
    """One (source, target, true pose) problem, float64."""
    face = rng.integers(0, 3, n)
    side = rng.choice([-0.5, 0.5], n)
    source = rng.uniform(-0.5, 0.5, (n, 3))
    source[np.arange(n), face] = side
    source *= BOX
    pose = np.eye(4)
    pose[:3, :3] = rotation_matrix(rng.normal(size=3), rng.uniform(0, np.pi))
    pose[:3, 3] = [0.03, -0.02, 0.70]
    target = source @ pose[:3, :3].T + pose[:3, 3] + 0.002 * rng.normal(size=(n, 3))
    out = rng.permutation(n)[: n // 10]
    target[out] = pose[:3, 3] + rng.uniform(-0.15, 0.15, (len(out), 3))
    return source, target, pose


def _umeyama_np(src, tgt, w):
    w = w / w.sum()
    mu_s, mu_t = w @ src, w @ tgt
    cov = ((tgt - mu_t) * w[:, None]).T @ (src - mu_s)
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    rot = u @ np.diag([1.0, 1.0, d]) @ vt
    return rot, mu_t - rot @ mu_s


def numpy_ransac(source, target, idx, threshold, refit_iterations=3):
    """The same algorithm as ransac_umeyama (rigid, all points valid), one sample, float64."""
    mu_s, mu_t = source.mean(0), target.mean(0)
    src, tgt = source - mu_s, target - mu_t
    thr_sq = threshold**2
    best = (-1, np.inf, None)
    for k in range(len(idx)):
        rot, trans = _umeyama_np(src[idx[k]], tgt[idx[k]], np.ones(idx.shape[1]))
        sq = np.sum((tgt - src @ rot.T - trans) ** 2, axis=1)
        inl = sq < thr_sq
        count, resid = int(inl.sum()), float(sq[inl].sum())
        if count > best[0] or (count == best[0] and resid < best[1]):
            best = (count, resid, inl)
    inl = best[2]
    for _ in range(refit_iterations):
        rot, trans = _umeyama_np(src, tgt, inl.astype(np.float64))
        inl = np.sum((tgt - src @ rot.T - trans) ** 2, axis=1) < thr_sq
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = trans + mu_t - rot @ mu_s
    return pose


def _median_time(fn, repeats):
    """Median (wall seconds, process CPU seconds) of `repeats` calls. CPU time (all threads)
    is reported too because the 2-core machine is shared: wall time then includes waiting."""
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return float(np.median(wall)), float(np.median(cpu))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smoke run: small sizes")
    args = parser.parse_args()
    n = 1000 if args.quick else 5000
    batches = (1, 4) if args.quick else (1, 64)
    repeats = 3 if args.quick else 10
    numpy_samples = 2 if args.quick else 16
    rng = np.random.default_rng(0)
    b_max = max(batches)
    problems = [make_problem(rng, n) for _ in range(b_max)]
    source = np.stack([p[0] for p in problems]).astype(np.float32)
    target = np.stack([p[1] for p in problems]).astype(np.float32)
    poses = np.stack([p[2] for p in problems])
    valid = np.ones((b_max, n), bool)
    keys = jax.random.split(jax.random.key(0), b_max)
    solve = jax.jit(ransac.batched_ransac_umeyama)

    rows, compile_s = [], {}
    for batch in batches:
        inputs = (keys[:batch], source[:batch], target[:batch], valid[:batch])
        inputs = jax.device_put(inputs)
        start = time.perf_counter()
        compiled = solve.lower(*inputs).compile()
        compile_s[batch] = time.perf_counter() - start
        fit = jax.block_until_ready(compiled(*inputs))
        wall, cpu = _median_time(lambda c=compiled, i=inputs: jax.block_until_ready(c(*i)), repeats)
        rows.append((batch, wall * 1e3 / batch, cpu * 1e3 / batch, fit))

    # numpy loop on the same hypotheses
    draw = jax.jit(jax.vmap(lambda k, v: ransac.sample_hypothesis_indices(k, v, 100, 5)))
    indices = np.asarray(draw(keys[:numpy_samples], jnp.asarray(valid[:numpy_samples])))
    src64, tgt64 = source.astype(np.float64), target.astype(np.float64)
    np_poses, np_wall, np_cpu = [], [], []
    for b in range(numpy_samples):
        threshold = ransac.DEFAULT_RELATIVE_THRESHOLD * float(np.ptp(src64[b], axis=0).max())
        args_b = (src64[b], tgt64[b], indices[b], threshold)
        wall, cpu = _median_time(lambda a=args_b: np_poses.append(numpy_ransac(*a)), 1)
        np_wall.append(wall)
        np_cpu.append(cpu)
    numpy_ms, numpy_cpu_ms = float(np.median(np_wall)) * 1e3, float(np.median(np_cpu)) * 1e3

    jax_poses = np.asarray(rows[-1][3].pose, np.float64)
    diff = rotation_error_deg(jax_poses[:numpy_samples], np.stack(np_poses))
    rot_err = rotation_error_deg(jax_poses, poses[: len(jax_poses)])
    trans_err = np.linalg.norm(jax_poses[:, :3, 3] - poses[: len(jax_poses), :3, 3], axis=-1)

    print(f"pose solver: N={n} correspondences, 10% outliers, 100 hypotheses x 5 points")
    header = f"{'implementation':<33} {'batch':>5} {'wall ms':>8} {'cpu ms':>8}"
    print(header + f" {'x numpy wall':>12} {'x numpy cpu':>11} {'x 15.6 ms':>9}   (per sample)")
    print(
        f"{'numpy loop (float64, same algo)':<33} {1:>5} {numpy_ms:>8.3f} {numpy_cpu_ms:>8.3f} "
        f"{1.0:>12.1f} {1.0:>11.1f} {OFFICIAL_MS / numpy_ms:>9.2f}"
    )
    for batch, ms, cpu_ms, _ in rows:
        print(
            f"{'jax jit batched (float32)':<33} {batch:>5} {ms:>8.3f} {cpu_ms:>8.3f} "
            f"{numpy_ms / ms:>12.1f} {numpy_cpu_ms / cpu_ms:>11.1f} {OFFICIAL_MS / ms:>9.2f}"
        )
    print(f"{'official solver (torch_baseline)':<33} {1:>5} {OFFICIAL_MS:>8.3f} {'-':>8}")
    print("compile time: " + ", ".join(f"batch {b}: {s:.2f} s" for b, s in compile_s.items()))
    print(
        f"jax vs numpy pose on the same hypotheses: rotation difference median "
        f"{np.median(diff):.1e}, max {np.max(diff):.1e} deg (float32 vs float64 at the threshold)"
    )
    print(
        f"jax accuracy: median rotation error {np.median(rot_err):.3f} deg, "
        f"median translation error {np.median(trans_err) * 1e3:.3f} mm"
    )
    machine = common.machine()
    print(
        f"machine: {machine['cpu_model']} ({machine['cpu_count']} CPUs), {machine['platform']}, "
        f"jax {machine['jax']}, device {machine['device']}, load average {machine['load_avg']}"
    )
    result = {
        "benchmark": "pose_solver",
        "machine": machine,
        "quick": args.quick,
        "num_points": n,
        "numpy_ms_per_sample": numpy_ms,
        "numpy_cpu_ms_per_sample": numpy_cpu_ms,
        "jax_ms_per_sample": {str(b): ms for b, ms, _, _ in rows},
        "jax_cpu_ms_per_sample": {str(b): cpu for b, _, cpu, _ in rows},
        "speedup_vs_numpy": {str(b): numpy_ms / ms for b, ms, _, _ in rows},
        "speedup_vs_numpy_cpu_time": {str(b): numpy_cpu_ms / cpu for b, _, cpu, _ in rows},
        "speedup_vs_official": {str(b): OFFICIAL_MS / ms for b, ms, _, _ in rows},
        "official_ms_per_sample": OFFICIAL_MS,
        "compile_s": {str(b): s for b, s in compile_s.items()},
        "max_rotation_difference_deg": float(np.max(diff)),
        "median_rotation_error_deg": float(np.median(rot_err)),
        "median_translation_error_mm": float(np.median(trans_err) * 1e3),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
