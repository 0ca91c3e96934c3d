"""BOP folders for the evaluation tests, written by hand in the documented layout
(docs/evaluation.md §10.1): cube models (HALF_MM half extent, DIAMETER_MM diameter), instances
given as `instance(...)`, depth consistent with each instance's GT translation (mm)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from helpers.dataset_folders import K_BOP, H, W, box_mask, rot
from o2a_jax.data.readers.ply import write_ply
from o2a_jax.data.record_settings import RecordSettings

# the record settings the evaluation-folder tests open these folders with
KW = RecordSettings(crop_size=16, max_symmetries=128, roc_rule="clip", min_query_pixels=1)
HALF_MM = 25.0  # cube models: extent 50 mm, box diagonal 86.6 mm
DIAMETER_MM = 80.0


def instance(obj, box, t_mm, visib=0.9, rotvec=(0.1, 0.2, 0.0)):
    """One annotation: object id, mask box (y0, x0, y1, x1), translation (mm), visib_fract."""
    return {"obj": obj, "box": box, "t": t_mm, "visib": visib, "rotvec": rotvec}


def write_bop_folder(root: Path, frames, *, objects=(1, 2), depth_scale=1.0, info=True) -> Path:
    """A BOP folder: frames {(scene, im_id): [instance(...), ...]}; the depth map holds each
    instance's GT depth inside its mask box (1.5 m elsewhere), so the units are consistent."""
    models = root / "models_eval"
    models.mkdir(parents=True)
    cube = HALF_MM * np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
    for obj in objects:
        write_ply(models / f"obj_{obj:06d}.ply", cube)
    models_info = {str(o): {"diameter": DIAMETER_MM} for o in objects}
    (models / "models_info.json").write_text(json.dumps(models_info))
    for scene in sorted({s for s, _ in frames}):
        sdir = root / "test" / f"{scene:06d}"
        for sub in ("rgb", "depth", "mask_visib"):
            (sdir / sub).mkdir(parents=True)
        cams, gts, infos = {}, {}, {}
        for (s, im), insts in sorted(frames.items()):
            if s != scene:
                continue
            cams[str(im)] = {"cam_K": K_BOP, "depth_scale": depth_scale}
            gts[str(im)], infos[str(im)] = [], []
            depth_mm = np.full((H, W), 1500.0)
            for k, a in enumerate(insts):
                R = rot(*a["rotvec"]).reshape(-1).tolist()
                gts[str(im)].append({"obj_id": a["obj"], "cam_R_m2c": R, "cam_t_m2c": a["t"]})
                y0, x0, y1, x1 = a["box"]
                entry = {"bbox_visib": [x0, y0, x1 - x0, y1 - y0]}
                if info:
                    entry["visib_fract"] = a["visib"]
                infos[str(im)].append(entry)
                depth_mm[y0:y1, x0:x1] = a["t"][2]
                cv2.imwrite(str(sdir / "mask_visib" / f"{im:06d}_{k:06d}.png"), box_mask(*a["box"]))
            rgb = np.random.default_rng(im + 100 * scene).integers(0, 255, (H, W, 3), np.uint8)
            cv2.imwrite(str(sdir / "rgb" / f"{im:06d}.png"), rgb)
            png = np.round(depth_mm / depth_scale).astype(np.uint16)
            cv2.imwrite(str(sdir / "depth" / f"{im:06d}.png"), png)
        (sdir / "scene_camera.json").write_text(json.dumps(cams))
        (sdir / "scene_gt.json").write_text(json.dumps(gts))
        (sdir / "scene_gt_info.json").write_text(json.dumps(infos))
    return root


# A reference instance's mask box and translation (mm): instances repeating both have T_rel = I,
# so the ROC oracle solves them exactly.
REF_BOX, REF_T = (5, 5, 25, 30), (0, 0, 800)


def write_targets(path: Path, entries) -> Path:
    """A BOP target list: entries (scene_id, im_id, obj_id, inst_count)."""
    path.write_text(json.dumps([dict(zip(("scene_id", "im_id", "obj_id", "inst_count"), e,
                                         strict=True)) for e in entries]))  # fmt: skip
    return path


# Object 1 three times in scene 1 image 4: barely visible first, then 0.8, then 0.5. The two
# visible ones repeat the reference's box and pose (T_rel = I), so the ROC oracle solves them
# exactly and a recall below 1 could only come from a wrong row.
CROWDED = {
    (1, 0): [instance(1, REF_BOX, REF_T)],
    (1, 4): [
        instance(1, (30, 40, 34, 44), (5, 0, 900), visib=0.004),
        instance(1, REF_BOX, REF_T, visib=0.8),
        instance(1, REF_BOX, REF_T, visib=0.5),
    ],
    (1, 6): [instance(2, (8, 8, 40, 50), (0, 0, 760))],
}
