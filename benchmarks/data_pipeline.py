"""Synthetic data pipeline throughput on ONE core: pairs/s of `SyntheticPairSource` at crop 192.

Pins the process to one CPU and one thread (OMP / BLAS), builds the source's objects first
(reported separately: a one-off cost per object), generates `--warmup` untimed pairs, then
`--pairs` consecutive pairs, and reports wall and CPU time per pair with a breakdown: rendering
(all renderer calls, through a timing wrapper of the Renderer protocol), make_pair_record
(re-run on the same views) and the rest (scene / camera sampling, background compositing,
retries). CPU time is the figure to quote on a shared machine (wall time includes waiting for
the core). Also times the numpy rasteriser on a 10k-triangle sphere at 640x480 (the reference
README's renderer comparison case).

    python benchmarks/data_pipeline.py --pairs 200 --image-sizes 256 192
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import common  # noqa: E402
import numpy as np  # noqa: E402

from o2a_jax.data.pairs import make_pair_record  # noqa: E402
from o2a_jax.data.synthetic.config import SyntheticConfig  # noqa: E402
from o2a_jax.data.synthetic.generator import SyntheticPairSource  # noqa: E402
from o2a_jax.render import Mesh, NumpyRasterizer  # noqa: E402


class TimedRenderer:
    """A Renderer that forwards to another and accumulates its CPU time and call count."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.seconds = 0.0
        self.calls = 0

    def render(self, meshes, poses, K, width, height, light=None):
        t0 = time.process_time()
        out = self.inner.render(meshes, poses, K, width, height, light)
        self.seconds += time.process_time() - t0
        self.calls += 1
        return out


def _uv_sphere(radius: float, n_lat: int, n_lon: int) -> Mesh:
    th = np.linspace(0, np.pi, n_lat + 1)[:, None]
    ph = np.linspace(0, 2 * np.pi, n_lon + 1)[None, :]
    xyz = (np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th) + 0 * ph)
    v = radius * np.stack(np.broadcast_arrays(*xyz), -1).reshape(-1, 3)
    i = (np.arange(n_lat)[:, None] * (n_lon + 1) + np.arange(n_lon)[None, :]).reshape(-1)
    f = np.concatenate(
        [np.stack([i, i + n_lon + 1, i + 1], 1), np.stack([i + 1, i + n_lon + 1, i + n_lon + 2], 1)]
    )
    return Mesh(v, f, vertex_colors=np.full(v.shape, 0.7))


def bench_sphere(repeats: int) -> dict:
    mesh = _uv_sphere(0.1, 50, 100)  # 10,000 triangles
    pose = np.eye(4)
    pose[2, 3] = 0.4
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    out = {"triangles": mesh.num_faces}
    for cull in (True, False):
        r = NumpyRasterizer(cull_backfaces=cull)
        r.render([mesh], [pose], K, 640, 480)
        t0 = time.process_time()
        for _ in range(repeats):
            r.render([mesh], [pose], K, 640, 480)
        out["cull_ms" if cull else "no_cull_ms"] = (time.process_time() - t0) / repeats * 1e3
    return out


def bench_pairs(image_size: int, n_pairs: int, num_objects: int, warmup: int) -> dict:
    cfg = SyntheticConfig(image_size=image_size, num_objects=num_objects)
    timed = TimedRenderer(NumpyRasterizer())
    source = SyntheticPairSource(cfg, "train", renderer=timed)
    t0 = time.process_time()
    for obj_id in source.object_ids:
        source.object(obj_id)
    source.clutter_assets()
    setup_s = time.process_time() - t0
    for i in range(warmup):  # pairs beyond the timed range: warms allocator and caches
        source.generate(len(source) - 1 - i)
    timed.seconds, timed.calls = 0.0, 0

    pairs = []
    w0, c0 = time.perf_counter(), time.process_time()
    for i in range(n_pairs):
        pairs.append(source.generate(i))
    wall = (time.perf_counter() - w0) / n_pairs
    cpu = (time.process_time() - c0) / n_pairs
    render_ms = timed.seconds / n_pairs * 1e3
    renders_per_pair = timed.calls / n_pairs

    t0 = time.process_time()
    for p in pairs:
        make_pair_record(
            p.ref.view, p.query.view, source.object_info(int(p.record["obj_id"])), source.settings
        )
    record_ms = (time.process_time() - t0) / n_pairs * 1e3
    visible = np.mean([p.ref.view.mask.sum() for p in pairs])
    return {
        "image_size": image_size,
        "crop_size": source.settings.crop_size,
        "pairs": n_pairs,
        "pairs_per_s_cpu": 1.0 / cpu,
        "pairs_per_s_wall": 1.0 / wall,
        "ms_per_pair_cpu": cpu * 1e3,
        "render_ms_per_pair": render_ms,
        "renders_per_pair": renders_per_pair,
        "make_pair_record_ms": record_ms,
        "other_ms": cpu * 1e3 - render_ms - record_ms,
        "object_setup_ms_per_object": setup_s / len(source.object_ids) * 1e3,
        "mean_ref_object_pixels": float(visible),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pairs", type=int, default=200)
    parser.add_argument("--image-sizes", type=int, nargs="+", default=[256, 192])
    parser.add_argument("--num-objects", type=int, default=32)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--sphere-repeats", type=int, default=10)
    parser.add_argument("--quick", action="store_true", help="smoke run: 10 pairs, 128 px")
    args = parser.parse_args()
    if args.quick:
        args.pairs, args.image_sizes, args.warmup, args.sphere_repeats = 10, [128], 2, 2
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

    rows = [bench_pairs(s, args.pairs, args.num_objects, args.warmup) for s in args.image_sizes]
    sphere = bench_sphere(args.sphere_repeats)

    print("Synthetic pair generation, one core, one thread (CPU time per pair)")
    head = (
        f"{'frame':>6} {'crop':>5} {'pairs/s cpu':>12} {'pairs/s wall':>13} {'ms/pair':>8} "
        f"{'render ms':>10} {'renders':>8} {'make_pair ms':>13} {'other ms':>9} {'obj px':>7}"
    )
    print(head)
    for r in rows:
        print(
            f"{r['image_size']:>6} {r['crop_size']:>5} {r['pairs_per_s_cpu']:>12.1f} "
            f"{r['pairs_per_s_wall']:>13.1f} {r['ms_per_pair_cpu']:>8.1f} "
            f"{r['render_ms_per_pair']:>10.1f} {r['renders_per_pair']:>8.2f} "
            f"{r['make_pair_record_ms']:>13.1f} {r['other_ms']:>9.1f} "
            f"{r['mean_ref_object_pixels']:>7.0f}"
        )
    print(f"object set-up (mesh, texture, diameter): {rows[0]['object_setup_ms_per_object']:.1f} "
          "ms per object, once per source")  # fmt: skip
    print(
        f"numpy rasteriser, {sphere['triangles']}-triangle sphere at 640x480: "
        f"{sphere['cull_ms']:.1f} ms (back-face culling), {sphere['no_cull_ms']:.1f} ms (none)"
    )

    machine = common.machine(cores_used=1)
    print("machine:", ", ".join(f"{k}={v}" for k, v in machine.items()))
    print(json.dumps({"benchmark": "data_pipeline", "machine": machine, "pairs": rows,
                      "sphere_640x480": sphere}))  # fmt: skip


if __name__ == "__main__":
    main()
