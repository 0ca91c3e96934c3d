"""Write synthetic scenes in the BOP scene-wise format (docs/evaluation.md §10.1).

Layout under `out_dir`:

    models/obj_XXXXXX.ply (+ obj_XXXXXX.png texture), models/models_info.json      (mm)
    models_eval/  (the same files: the meshes are already the evaluation models)
    <split_dir>/<scene:06d>/scene_camera.json, scene_gt.json, scene_gt_info.json,
        rgb/<im:06d>.png, depth/<im:06d>.png (uint16, mm = value x depth_scale),
        mask/<im:06d>_000000.png, mask_visib/<im:06d>_000000.png

Scene `s` is pair `s` of the source: image 0 is its reference view and image 1 its query view
(bit-identical RGB, depth up to the uint16 quantisation `depth_scale` mm, the same K and pose);
images 2.. are further views of the same scene (cameras drawn from a separate seed stream). Each
scene annotates one object (the target, gt index k = 0); clutter and occluders are unannotated.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from o2a_jax.render.mesh import Mesh

from .generator import SPLITS, SyntheticPairSource
from .scenes import Placed, random_unit, render_view, sample_camera

BOP_VIEWS_STREAM = 6


def write_ply(path: Path, mesh: Mesh, texture_name: str | None = None) -> None:
    """Binary little-endian PLY in millimetres: x y z nx ny nz [red green blue | texture_u
    texture_v] per vertex, faces as `vertex_indices` lists (a `TextureFile` comment if textured)."""
    v = mesh.vertices.astype(np.float64) * 1e3
    fields = [(n, "<f4") for n in ("x", "y", "z", "nx", "ny", "nz")]
    header = ["ply", "format binary_little_endian 1.0"]
    if texture_name is not None:
        header.append(f"comment TextureFile {texture_name}")
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
    elif mesh.vertex_colors is not None:
        fields += [(n, "u1") for n in ("red", "green", "blue")]
    data = np.zeros(v.shape[0], dtype=fields)
    for k, n in enumerate("xyz"):
        data[n] = v[:, k]
    normals = mesh.vertex_normals()
    for k, n in enumerate(("nx", "ny", "nz")):
        data[n] = normals[:, k]
    if texture_name is not None:
        data["texture_u"], data["texture_v"] = mesh.uvs[:, 0], mesh.uvs[:, 1]
    elif mesh.vertex_colors is not None:
        rgb = np.round(np.clip(mesh.vertex_colors, 0, 1) * 255).astype(np.uint8)
        for k, n in enumerate(("red", "green", "blue")):
            data[n] = rgb[:, k]
    header.append(f"element vertex {v.shape[0]}")
    ply_types = {"<f4": "float", "u1": "uchar"}
    header += [f"property {ply_types[t]} {n}" for n, t in fields]
    header += [f"element face {mesh.num_faces}", "property list uchar int vertex_indices"]
    header.append("end_header")
    faces = np.zeros(mesh.num_faces, dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    faces["n"] = 3
    faces["idx"] = mesh.faces
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(data.tobytes())
        f.write(faces.tobytes())


def _bbox(mask: np.ndarray) -> list[int]:
    """BOP [x, y, w, h] of a mask ([-1, -1, -1, -1] when empty)."""
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return [-1, -1, -1, -1]
    return [
        int(xs.min()),
        int(ys.min()),
        int(xs.max() - xs.min() + 1),
        int(ys.max() - ys.min() + 1),
    ]


def _write_models(source: SyntheticPairSource, root: Path) -> None:
    for folder in ("models", "models_eval"):
        out = root / folder
        out.mkdir(parents=True, exist_ok=True)
        for obj_id in source.object_ids:
            mesh = source.object_model(obj_id)
            tex_name = None
            if mesh.texture is not None:
                tex_name = f"obj_{obj_id:06d}.png"
                cv2.imwrite(str(out / tex_name), mesh.texture[:, :, ::-1])
            write_ply(out / f"obj_{obj_id:06d}.ply", mesh, tex_name)
        with open(out / "models_info.json", "w") as f:
            json.dump(source.models_info(), f, indent=1)


def write_bop_dataset(
    source: SyntheticPairSource,
    out_dir: str | Path,
    num_scenes: int,
    views_per_scene: int,
    *,
    split_dir: str | None = None,
    depth_scale: float = 0.1,
) -> Path:
    """Write pairs 0..num_scenes-1 of `source` as BOP scenes (module docstring); returns the
    split folder. views_per_scene >= 2; depth_scale in mm per depth-png unit (0.1: max 6.5 m)."""
    if not 1 <= num_scenes <= len(source):
        raise ValueError(f"num_scenes: expected 1..{len(source)}, got {num_scenes}")
    if views_per_scene < 2:
        raise ValueError(
            f"views_per_scene: expected >= 2 (reference and query), got {views_per_scene}"
        )
    if not depth_scale > 0:
        raise ValueError(f"depth_scale: expected > 0 mm per unit, got {depth_scale}")
    root = Path(out_dir)
    _write_models(source, root)
    split_root = root / (split_dir or source.split)
    clutter = source.clutter_assets()
    for s in range(num_scenes):
        pair = source.generate(s)
        views = [pair.ref, pair.query, *_more_views(source, pair, s, views_per_scene, clutter)]
        _write_scene(split_root / f"{s:06d}", source, pair.scene.target, views, depth_scale)
    return split_root


def _more_views(source: SyntheticPairSource, pair, index: int, views: int, clutter) -> list:
    """Views 2..views-1 of pair `index`'s scene, cameras from their own seed stream;
    clutter: `source.clutter_assets()`."""
    cfg = source.config
    obj = pair.scene.target
    rng = np.random.default_rng(
        np.random.SeedSequence([cfg.seed, BOP_VIEWS_STREAM, SPLITS[source.split], index])
    )
    more = []
    for _ in range(views - 2):
        cam = sample_camera(rng, cfg, obj.diameter_m, random_unit(rng))
        more.append(render_view(rng, source.renderer, pair.scene, cam, cfg, *clutter))
    return more


def _write_scene(scene_dir: Path, source, obj, views: list, depth_scale: float) -> None:
    """One BOP scene folder: each view's images and the three scene annotation files."""
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    cams, gts, infos = {}, {}, {}
    for im, rv in enumerate(views):
        view = rv.view
        amodal = _amodal_mask(source, Placed(obj.mesh, np.eye(4)), view.pose, view.K)
        depth_units = np.round(np.asarray(view.depth, np.float64) * 1e3 / depth_scale)
        if depth_units.max() > 65535:
            raise ValueError(
                f"depth_scale: {depth_scale} mm overflows uint16 at {view.depth.max():.2f} m"
            )
        _write_images(scene_dir, f"{im:06d}", view, amodal, depth_units)
        cams[str(im)] = {
            "cam_K": [float(x) for x in np.asarray(view.K).reshape(-1)],
            "depth_scale": float(depth_scale),
        }
        gts[str(im)] = [_gt_entry(obj.obj_id, view.pose)]
        infos[str(im)] = [_gt_info(amodal, view.mask, depth_units)]
    for fname, content in (
        ("scene_camera.json", cams),
        ("scene_gt.json", gts),
        ("scene_gt_info.json", infos),
    ):
        with open(scene_dir / fname, "w") as f:
            json.dump(content, f, indent=1)


def _write_images(scene_dir: Path, name: str, view, amodal: np.ndarray, depth_units) -> None:
    """rgb, depth (uint16 `depth_units`), mask (amodal) and mask_visib PNGs of one view."""
    cv2.imwrite(str(scene_dir / "rgb" / f"{name}.png"), view.rgb[:, :, ::-1])
    cv2.imwrite(str(scene_dir / "depth" / f"{name}.png"), depth_units.astype(np.uint16))
    cv2.imwrite(str(scene_dir / "mask" / f"{name}_000000.png"), amodal.astype(np.uint8) * 255)
    cv2.imwrite(
        str(scene_dir / "mask_visib" / f"{name}_000000.png"), view.mask.astype(np.uint8) * 255
    )


def _gt_entry(obj_id: int, pose) -> dict:
    """A scene_gt.json entry: the model -> camera rotation and translation (mm)."""
    pose = np.asarray(pose, np.float64)
    return {
        "obj_id": int(obj_id),
        "cam_R_m2c": [float(x) for x in pose[:3, :3].reshape(-1)],
        "cam_t_m2c": [float(x) for x in pose[:3, 3] * 1e3],
    }


def _gt_info(amodal: np.ndarray, visible: np.ndarray, depth_units: np.ndarray) -> dict:
    """A scene_gt_info.json entry from the amodal and visible (H, W) bool masks."""
    n_all, n_vis = int(amodal.sum()), int(visible.sum())
    return {
        "bbox_obj": _bbox(amodal),
        "bbox_visib": _bbox(visible),
        "px_count_all": n_all,
        "px_count_valid": int((amodal & (depth_units > 0)).sum()),
        "px_count_visib": n_vis,
        "visib_fract": float(n_vis / n_all) if n_all else 0.0,
    }


def _amodal_mask(source, placed: Placed, cam_pose: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) bool full (unoccluded) mask of the target alone."""
    size = source.config.image_size
    out = source.renderer.render([placed.mesh], [cam_pose @ placed.pose], K, size, size)
    return out.instance == 0
