"""A small stand-in for One2Any with the same call signature, for trainer tests.

`FakeOne2Any()(query_rgb (B,H,W,3), ref_cond (B,H,W,7), *, train) -> {"pred_nocs": (B,H,W,3)}`
with the real model's top-level parameter groups (`vae` frozen, `unet` lr x0.01, `decoder`), a
BatchNorm (collection `batch_stats`) whose statistics can be taken over a mapped axis, and outputs
in [0, 1]. Also `random_batch`: pair batches that follow o2a_jax.data.record.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

from o2a_jax.data.record import PAIR_FIELDS
from o2a_jax.geometry.pose import random_rotation


class FakeOne2Any(nn.Module):
    """Convs "vae", "ref_encoder" -> "unet" -> 1x1 "fusion" -> BatchNorm -> "decoder" -> sigmoid."""

    features: int = 8
    bn_axis_name: str | None = None

    @nn.compact
    def __call__(self, query_rgb, ref_cond, *, train: bool):
        x = nn.Conv(self.features, (3, 3), name="vae")(2.0 * query_rgb - 1.0)
        r = nn.Conv(self.features, (3, 3), name="ref_encoder")(ref_cond)
        h = nn.Conv(self.features, (3, 3), name="unet")(jnp.tanh(x) + jnp.tanh(r))
        # no bias right before BatchNorm: its gradient would be rounding noise only
        h = nn.Conv(self.features, (1, 1), use_bias=False, name="fusion")(nn.relu(h))
        h = nn.BatchNorm(
            use_running_average=not train,
            momentum=0.9,
            epsilon=1e-5,
            axis_name=self.bn_axis_name,
            name="fusion_bn",
        )(h)
        out = nn.Conv(3, (3, 3), name="decoder")(nn.relu(h))
        return {"pred_nocs": nn.sigmoid(out)}


def _pose(rng: np.random.Generator, dist: float = 0.8) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    T[:3, 3] = rng.normal(scale=0.05, size=3) + np.array([0.0, 0.0, dist])
    return T


def random_batch(
    seed: int, batch: int = 8, size: int = 16, max_symmetries: int = 4
) -> dict[str, np.ndarray]:
    """A host pair batch with every record field, consistent poses, ROC maps and symmetries.

    Query points are random points of a 0.1 m object seen in the query camera; `query_roc` is
    their exact GT ROC; sample i has `1 + i % max_symmetries` valid symmetries (identity first,
    then rotations about the model z axis), the rest padded with garbage that must be ignored.
    """
    rng = np.random.default_rng(seed)
    out: dict[str, list] = {k: [] for k in PAIR_FIELDS}
    for i in range(batch):
        ref_pose, query_pose = _pose(rng), _pose(rng)
        rel = query_pose @ np.linalg.inv(ref_pose)
        model_pts = rng.uniform(-0.05, 0.05, size=(size, size, 3))
        q_pts = model_pts @ query_pose[:3, :3].T + query_pose[:3, 3]
        r_pts = model_pts @ ref_pose[:3, :3].T + ref_pose[:3, 3]
        mask = rng.uniform(size=(size, size)) < 0.7
        lo, hi = r_pts.reshape(-1, 3).min(0), r_pts.reshape(-1, 3).max(0)
        s = 1.0 / (1.1 * (hi - lo).max())
        S = np.eye(4)
        S[:3, :3] *= s
        S[:3, 3] = -s * (hi + lo) / 2
        inv_rel = np.linalg.inv(rel)
        roc = (q_pts @ inv_rel[:3, :3].T + inv_rel[:3, 3]) @ S[:3, :3].T + S[:3, 3] + 0.5
        count = 1 + i % max_symmetries
        syms = np.tile(np.eye(4), (max_symmetries, 1, 1))
        for k in range(1, max_symmetries):
            if k < count:
                ang = 2 * np.pi * k / count
                c, sn = np.cos(ang), np.sin(ang)
                syms[k, :3, :3] = [[c, -sn, 0], [sn, c, 0], [0, 0, 1]]
            else:
                syms[k] = rng.normal(size=(4, 4)) * 10.0
        K = np.array([[100.0, 0, size / 2], [0, 100.0, size / 2], [0, 0, 1]])
        rec = {
            "ref_rgb": rng.uniform(size=(size, size, 3)),
            "ref_mask": np.ones((size, size), bool),
            "ref_points": r_pts,
            "ref_roc": r_pts @ S[:3, :3].T + S[:3, 3] + 0.5,
            "ref_K": K,
            "ref_K_full": K,
            "ref_pose": ref_pose,
            "query_rgb": rng.uniform(size=(size, size, 3)),
            "query_mask": mask,
            "query_points": q_pts * mask[..., None],
            "query_roc": roc * mask[..., None],
            "query_K": K,
            "query_K_full": K,
            "query_pose": query_pose,
            "roc_scale": S,
            "rel_pose": rel,
            "sym_transforms": syms,
            "sym_count": np.int32(count),
            "obj_id": np.int32(i),
            "diameter": np.float32(0.17),
        }
        for k, v in rec.items():
            out[k].append(v)
    return {k: np.stack(v).astype(PAIR_FIELDS[k].dtype) for k, v in out.items()}
