"""A training batch in the official loaders' layout, and its pair-record equivalent.

The file is an .npz whose keys are the official batch dict's, nested keys flattened with "/",
each array laid out as the official loaders give it, so a batch dumped from the official code
(`{k: v.numpy()}` of one loader batch) can be fed to both implementations:

| key | shape | meaning |
|---|---|---|
| image | (B, 3, H, W) | query RGB in [0, 1] |
| mask | (B, H, W) or (B, 1, H, W) | query object pixels, float {0, 1} |
| roi_pcl | (B, H, W, 3) | query point map, query camera (0 off-mask); channels last |
| nocs | (B, 3, H, W) | stored query ROC map (the loss's candidate 0) |
| nocs_pose | (B, 4, 4) | T_rel, reference camera -> query camera |
| ref_data/ref_rgb | (B, 3, H, W) | reference RGB in [0, 1] |
| ref_data/ref_mask | (B, H, W) or (B, 1, H, W) | reference object pixels, float {0, 1} |
| ref_data/ref_nocs | (B, 3, H, W) | reference ROC map |
| ref_data/ref_pose | (B, 4, 4) | object -> reference camera |
| ref_data/ref_scale_matrix | (B, 4, 4) | the ROC scale matrix S |
| dis_sym | (B, S, 4, 4) | discrete symmetries, all-zero = none; S = 3 (training), 8 (test) |
| con_sym | (B, 3, 6) | continuous symmetries (axis, offset), all-zero = none |

`roi_pcl` is the only channels-last image: the official loader never transposes it, and its
training step reads it as `pcl[b, mask]`. This module's earlier files held it as (B, 3, H, W);
those are refused with an error saying so (transpose with `np.moveaxis(x, 1, -1)`), rather than
guessed from the shape (H or W may be 3). Symmetry translations are used as the file gives them
(the same numbers reach both sides).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from o2a_jax.geometry.pose import random_rotation
from o2a_jax.geometry.symmetry import symmetry_transforms
from o2a_jax.parity.torch_train import SYMMETRY_STEP

IMAGES = ("image", "nocs", "ref_data/ref_rgb", "ref_data/ref_nocs")  # (B, 3, H, W)
POINT_MAP = "roi_pcl"  # (B, H, W, 3)
MASKS = ("mask", "ref_data/ref_mask")
POSES = ("nocs_pose", "ref_data/ref_pose", "ref_data/ref_scale_matrix")
KEYS = IMAGES + (POINT_MAP,) + MASKS + POSES + ("dis_sym", "con_sym")
DISCRETE_SLOTS = (3, 8)  # the official training / test loaders' padding of dis_sym


def load_batch(path: str | Path) -> dict[str, np.ndarray]:
    """The official-layout batch from `path`, float32, masks as (B, H, W); ValueError naming
    the file and key for a missing key or a wrong shape (module docstring)."""
    with np.load(path) as f:
        missing = [k for k in KEYS if k not in f.files]
        if missing:
            raise ValueError(f"{path}: missing batch keys {missing} (expected {list(KEYS)})")
        batch = {k: np.asarray(f[k], np.float32) for k in KEYS}
    b, _, h, w = batch["image"].shape if batch["image"].ndim == 4 else (None,) * 4
    if b is None or batch["image"].shape[1] != 3:
        raise ValueError(f"{path}: image: expected (B, 3, H, W), got {batch['image'].shape}")
    _check_point_map(path, batch[POINT_MAP].shape, (b, h, w, 3))
    _check_discrete(path, batch["dis_sym"].shape, b)
    want = {k: (b, 3, h, w) for k in IMAGES}
    want.update({k: (b, 4, 4) for k in POSES})
    want["con_sym"] = (b, 3, 6)
    for key in MASKS:
        if batch[key].shape == (b, 1, h, w):
            batch[key] = batch[key][:, 0]
        want[key] = (b, h, w)
    for key, shape in want.items():
        if batch[key].shape != shape:
            raise ValueError(f"{path}: {key}: expected shape {shape}, got {batch[key].shape}")
    return batch


def _check_point_map(path, shape: tuple, want: tuple) -> None:
    if shape == want:
        return
    hint = ""
    if shape == (want[0], 3, want[1], want[2]):
        hint = (
            "; this is the earlier o2a channels-first layout, the official loader's is channels"
            " last: np.moveaxis(roi_pcl, 1, -1)"
        )
    raise ValueError(f"{path}: {POINT_MAP}: expected shape {want} (B, H, W, 3), got {shape}{hint}")


def _check_discrete(path, shape: tuple, batch: int) -> None:
    """dis_sym must be (batch, S, 4, 4) with S one of DISCRETE_SLOTS."""
    if shape in [(batch, s, 4, 4) for s in DISCRETE_SLOTS]:
        return
    slots = " or ".join(str(s) for s in DISCRETE_SLOTS)
    want = (batch, DISCRETE_SLOTS[0], 4, 4)
    raise ValueError(f"{path}: dis_sym: expected shape {want} (S = {slots}), got {shape}")


def _model_info(dis_sym: np.ndarray, con_sym: np.ndarray) -> dict:
    return {
        "symmetries_discrete": [m.reshape(-1).tolist() for m in dis_sym if np.any(m)],
        "symmetries_continuous": [
            {"axis": r[:3].tolist(), "offset": r[3:6].tolist()} for r in con_sym if np.any(r)
        ],
    }


def to_pair_batch(batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The loss's and model's pair-record fields (o2a_jax.data.record, NHWC) of an official
    batch; symmetry sets expanded by `geometry.symmetry_transforms` (step 0.05, file units) and
    padded with identities to the batch's largest."""
    nhwc = lambda x: np.ascontiguousarray(np.transpose(x, (0, 2, 3, 1)))  # noqa: E731
    sets = [
        symmetry_transforms(_model_info(d, c), max_sym_disc_step=SYMMETRY_STEP, unit_scale=1.0)
        for d, c in zip(batch["dis_sym"], batch["con_sym"], strict=True)
    ]
    width = max(count for _, count in sets)
    padded = np.tile(np.eye(4, dtype=np.float32), (len(sets), width, 1, 1))
    for i, (transforms, count) in enumerate(sets):
        padded[i, :count] = transforms[:count]
    return {
        "query_rgb": nhwc(batch["image"]),
        "query_mask": batch["mask"] > 0.5,
        "query_points": np.ascontiguousarray(batch[POINT_MAP]),  # already (B, H, W, 3)
        "query_roc": nhwc(batch["nocs"]),
        "rel_pose": batch["nocs_pose"],
        "ref_rgb": nhwc(batch["ref_data/ref_rgb"]),
        "ref_roc": nhwc(batch["ref_data/ref_nocs"]),
        "ref_mask": batch["ref_data/ref_mask"] > 0.5,
        "ref_pose": batch["ref_data/ref_pose"],
        "roc_scale": batch["ref_data/ref_scale_matrix"],
        "sym_transforms": padded,
        "sym_count": np.asarray([count for _, count in sets], np.int32),
    }


def example_batch(size: int = 64, seed: int = 0) -> dict[str, np.ndarray]:
    """Two consistent pairs in the official layout: a cylinder-like object (radius 4 cm,
    height 10 cm, metres) with a discrete symmetry (180 deg about z) in pair 0 and a continuous
    one (about z through the origin) in pair 1; random RGB, 70 % masks, the stored ROC maps
    exact (S inv(T_rel) x_q + 0.5), so the loss picks a symmetric candidate wherever the
    prediction lies nearer one."""
    rng = np.random.default_rng(seed)
    keys = {k: [] for k in KEYS}
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    for pair in range(2):
        poses = []
        for _ in range(2):
            pose = np.eye(4)
            pose[:3, :3] = random_rotation(rng)
            pose[:3, 3] = rng.uniform(-0.05, 0.05, 3) + [0.0, 0.0, 0.6]
            poses.append(pose)
        ref_pose, query_pose = poses
        rel = query_pose @ np.linalg.inv(ref_pose)
        angle = rng.uniform(0, 2 * np.pi, (2, size, size))
        radius = 0.04 * np.sqrt(rng.uniform(size=(2, size, size)))
        height = rng.uniform(-0.05, 0.05, (2, size, size))
        model = np.stack([radius * np.cos(angle), radius * np.sin(angle), height], axis=-1)
        masks = rng.uniform(size=(2, size, size)) < 0.7
        ref_pts = model[0] @ ref_pose[:3, :3].T + ref_pose[:3, 3]
        query_pts = model[1] @ query_pose[:3, :3].T + query_pose[:3, 3]
        visible = ref_pts[masks[0]]
        lo, hi = visible.min(axis=0), visible.max(axis=0)
        s = 1.0 / (1.1 * (hi - lo).max())
        scale = np.eye(4)
        scale[:3, :3] *= s
        scale[:3, 3] = -s * (hi + lo) / 2
        to_roc = scale @ np.linalg.inv(rel)
        ref_roc = (ref_pts @ scale[:3, :3].T + scale[:3, 3] + 0.5) * masks[0][..., None]
        nocs = (query_pts @ to_roc[:3, :3].T + to_roc[:3, 3] + 0.5) * masks[1][..., None]
        dis, con = np.zeros((3, 4, 4)), np.zeros((3, 6))
        if pair == 0:
            dis[0] = flip
        else:
            con[0, :3] = [0.0, 0.0, 1.0]
        chw = lambda a: np.transpose(a, (2, 0, 1))  # noqa: E731
        values = {
            "image": rng.uniform(size=(3, size, size)),
            "mask": masks[1].astype(np.float32),
            "roi_pcl": query_pts * masks[1][..., None],  # channels last, as the loader
            "nocs": chw(nocs),
            "nocs_pose": rel,
            "ref_data/ref_rgb": rng.uniform(size=(3, size, size)),
            "ref_data/ref_mask": masks[0].astype(np.float32),
            "ref_data/ref_nocs": chw(ref_roc),
            "ref_data/ref_pose": ref_pose,
            "ref_data/ref_scale_matrix": scale,
            "dis_sym": dis,
            "con_sym": con,
        }
        for key, value in values.items():
            keys[key].append(value)
    return {k: np.stack(v).astype(np.float32) for k, v in keys.items()}


def main(argv: list[str] | None = None) -> int:
    """`python -m o2a_jax.parity.batch_file --example OUT.npz [--size 64] [--seed 0]`."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m o2a_jax.parity.batch_file")
    p.add_argument("--example", required=True, help="write `example_batch` to this .npz")
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    np.savez(args.example, **example_batch(args.size, args.seed))
    print(f"wrote {args.example}: 2 pairs at {args.size} x {args.size}, official batch keys")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
