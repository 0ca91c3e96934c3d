"""Pair records for the shard and loader tests: `real_record(seed)` through make_pair_record
(crop CROP, NSYM symmetry slots; smooth images, so JPEG round trips are meaningful) and
`tiny_record(i)`, random 4 x 4 fields of the pair schema with obj_id = i."""

import numpy as np

from o2a_jax.data.pairs import ObjectInfo, View, make_pair_record
from o2a_jax.data.record import PAIR_FIELDS

CROP, NSYM = 24, 3


def _views(seed):
    rng = np.random.default_rng(seed)
    K = np.array([[120.0, 0.0, 30.0], [0.0, 118.0, 26.0], [0.0, 0.0, 1.0]])
    rows, cols = np.mgrid[0:50, 60:120][0], np.mgrid[0:50, 0:60][1]
    views = []
    for v in range(2):
        mask = np.zeros((50, 60), bool)
        y, x = rng.integers(2, 15, 2)
        mask[y : y + 25 + 5 * v, x : x + 30] = True
        depth = (0.6 + 0.002 * cols + 0.001 * rows + 0.01 * v).astype(np.float32)
        depth[rng.random((50, 60)) < 0.05] = 0.0
        pose = np.eye(4)
        pose[:3, 3] = [0.01 * v, 0.0, 0.6]
        shade = (2 * cols + 3 * rows)[..., None] + np.array([0, 40, 90]) + 30 * v
        rgb = (shade % 256).astype(np.uint8)  # smooth, so the JPEG test is meaningful
        views.append(View(rgb=rgb, depth=depth, mask=mask, K=K, pose=pose))
    return views


def real_record(seed):
    ref, query = _views(seed)
    info = {
        "diameter": 50.0,
        "symmetries_discrete": [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]],
    }
    return make_pair_record(
        ref, query, ObjectInfo(seed, 0.05, info), crop_size=CROP, max_symmetries=NSYM,
        roc_rule="clip", min_query_pixels=10,
    )  # fmt: skip


def tiny_record(i):
    rng = np.random.default_rng(i)
    mask = rng.random((4, 4)) < 0.5
    rec = {}
    for name, spec in PAIR_FIELDS.items():
        shape = tuple({"H": 4, "W": 4, "S": 2}.get(d, d) for d in spec.shape)
        rec[name] = rng.random(shape).astype(spec.dtype)
    rec["query_mask"] = rec["ref_mask"] = mask
    rec["obj_id"] = np.asarray(i, np.int32)
    return rec
