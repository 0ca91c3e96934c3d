"""Dataset folders written by hand in each reader's layout (BOP, FoundationPose, Real275) and
the small images they are built from; H x W = 48 x 64 pixels, depth PNGs in mm."""

import json
import pickle

import cv2
import numpy as np

from o2a_jax.data.readers.ply import write_ply
from o2a_jax.data.record_settings import RecordSettings

H, W = 48, 64
PAIR_KW = RecordSettings(crop_size=16, max_symmetries=64, roc_rule="clip", min_query_pixels=10)


def rot(rx, ry, rz):
    R, _ = cv2.Rodrigues(np.array([rx, ry, rz], np.float64))
    return R


def box_mask(y0, x0, y1, x1):
    m = np.zeros((H, W), np.uint8)
    m[y0:y1, x0:x1] = 255
    return m


def depth_png(mm):
    rows, cols = np.mgrid[0:H, 0:W]
    return (mm + 3 * cols + 2 * rows).astype(np.uint16)


K_BOP = [500.0, 0.0, 32.0, 0.0, 510.0, 24.0, 0.0, 0.0, 1.0]
# (scene, im_id) -> list of (obj_id, mask box, R rotvec, t mm)
BOP_FRAMES = {
    (1, 0): [(1, (5, 5, 25, 30), (0.1, 0, 0), (10, 0, 800))],
    (1, 3): [
        (2, (20, 30, 44, 60), (0, 0.2, 0), (0, 5, 700)),
        (1, (4, 4, 24, 28), (0, 0, 0.3), (12, 1, 810)),
    ],
    (1, 7): [(1, (6, 8, 30, 34), (0.2, 0.1, 0), (9, 2, 790))],
    (2, 1): [(2, (10, 10, 40, 50), (0.3, 0, 0.1), (-5, 0, 900))],
    (2, 2): [(2, (12, 12, 40, 52), (0.2, 0, 0.1), (-4, 1, 910))],
}
DEPTH_SCALE = {1: 1.0, 2: 0.1}


def write_bop(root, broken_frame=True):
    models = root / "models_eval"
    models.mkdir(parents=True)
    info = {
        "1": {"diameter": 120.0},
        "2": {
            "diameter": 80.0,
            "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
        },
    }
    (models / "models_info.json").write_text(json.dumps(info))
    write_ply(models / "obj_000001.ply", np.array([[40.0, 0, 0], [0, 80, 0], [0, 0, 120]]))
    write_ply(models / "obj_000002.ply", np.array([[25.0, 25, 25], [-25, -25, -25]]), binary=False)
    for scene in (1, 2):
        sdir = root / "test" / f"{scene:06d}"
        for sub in ("rgb", "depth", "mask_visib"):
            (sdir / sub).mkdir(parents=True)
        cams, gts, infos = {}, {}, {}
        frames = sorted((im, v) for (s, im), v in BOP_FRAMES.items() if s == scene)
        for im, objs in frames:
            cams[str(im)] = {"cam_K": K_BOP, "depth_scale": DEPTH_SCALE[scene]}
            gts[str(im)] = [
                {"obj_id": o, "cam_R_m2c": rot(*r).reshape(-1).tolist(), "cam_t_m2c": list(t)}
                for o, _, r, t in objs
            ]
            infos[str(im)] = [
                {"bbox_visib": [b[1], b[0], b[3] - b[1], b[2] - b[0]], "visib_fract": 0.9}
                for _, b, _, _ in objs
            ]
            rgb = np.random.default_rng(im + 10 * scene).integers(0, 255, (H, W, 3), np.uint8)
            cv2.imwrite(str(sdir / "rgb" / f"{im:06d}.png"), rgb)
            depth_mm = 700 if scene == 1 else 8800  # raw PNG units; x depth_scale = mm
            cv2.imwrite(str(sdir / "depth" / f"{im:06d}.png"), depth_png(depth_mm))
            for k, (_, box, _, _) in enumerate(objs):
                cv2.imwrite(str(sdir / "mask_visib" / f"{im:06d}_{k:06d}.png"), box_mask(*box))
        if broken_frame and scene == 2:
            cams["5"] = {"cam_K": K_BOP[:8], "depth_scale": 0.1}  # 8 numbers: broken entry
            gts["5"] = [
                {"obj_id": 2, "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 1]}
            ]
        (sdir / "scene_camera.json").write_text(json.dumps(cams))
        (sdir / "scene_gt.json").write_text(json.dumps(gts))
        (sdir / "scene_gt_info.json").write_text(json.dumps(infos))
    return root


# -------------------------------------------------------------------------- FoundationPose
def cv_cam_in_world(rotvec, position):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rot(*rotvec), position
    return T


def write_fp_product(pdir, cam_in_world_cv, ids, mapping, occlusion, focal=20.0, aperture=30.0):
    for sub in ("rgb", "distance_to_image_plane", "instance_segmentation", "camera_params",
                "bounding_box_2d_loose"):  # fmt: skip
        (pdir / sub).mkdir(parents=True)
    rgb = np.full((H, W, 3), 100, np.uint8)
    cv2.imwrite(str(pdir / "rgb" / "rgb_000000.png"), rgb)
    depth = np.full((H, W), np.inf, np.float32)
    depth[ids >= 2] = 1.5
    np.save(pdir / "distance_to_image_plane" / "distance_to_image_plane_000000.npy", depth)
    rgba = ids.astype("<u4").view(np.uint8).reshape(H, W, 4)  # uint32 as RGBA bytes
    cv2.imwrite(str(pdir / "instance_segmentation" / "instance_segmentation_000000.png"),
                rgba[:, :, [2, 1, 0, 3]])  # fmt: skip
    seg_map = pdir / "instance_segmentation" / "instance_segmentation_mapping_000000.json"
    seg_map.write_text(json.dumps(mapping))
    gl_in_world = cam_in_world_cv @ np.diag([1.0, -1.0, -1.0, 1.0])
    world_in_gl = np.linalg.inv(gl_in_world)
    params = {
        "cameraViewTransform": world_in_gl.T.reshape(-1).tolist(),  # column-major
        "cameraFocalLength": focal,
        "cameraAperture": [aperture, aperture * H / W],
        "renderProductResolution": [W, H],
    }
    (pdir / "camera_params" / "camera_params_000000.json").write_text(json.dumps(params))
    names = sorted(occlusion)
    table = np.zeros(len(names), np.dtype([("semanticId", "<u4"), ("x_min", "<i4"),
                                           ("occlusionRatio", "<f4")]))  # fmt: skip
    table["occlusionRatio"] = [occlusion[n] for n in names]
    np.save(pdir / "bounding_box_2d_loose" / "bounding_box_2d_loose_000000.npy", table)
    paths = [f"/World/objects/gso_{n}/mesh" for n in names]
    (pdir / "bounding_box_2d_loose" / "bounding_box_2d_loose_prim_paths_000000.json").write_text(
        json.dumps(paths)
    )


def fp_ob_in_world():
    T = np.eye(4)
    T[:3, :3] = rot(0.1, 0.4, -0.2) * 0.5  # scale 0.5 baked into the transform
    T[:3, 3] = [0.1, -0.2, 0.05]
    return T


def write_fp(root):
    sub = root / "gso" / "scene_0" / "0"
    sub.mkdir(parents=True)
    ob = fp_ob_in_world()
    box = np.eye(4)
    states = {"objects": {
        "mug": {"transform_matrix_world": ob.T.reshape(-1).tolist(), "scale": [0.5] * 3},
        "box": {"transform_matrix_world": box.T.reshape(-1).tolist(), "scale": [1.0] * 3},
    }}  # fmt: skip
    (sub / "states.json").write_text(json.dumps(states))
    ids = np.zeros((H, W), np.int64)
    ids[5:30, 10:40] = 70000  # mug: an id above 65535 exercises the 4-byte encoding
    ids[30:45, 40:60] = 3  # box
    ids[0:3, :] = 1
    mapping = {"0": "BACKGROUND", "1": "UNLABELLED", "70000": "/World/objects/gso_mug/mesh",
               "3": "/World/objects/gso_box/mesh", "9": "/World/ground/plane"}  # fmt: skip
    frame = sub / "000000"
    cams = {
        "RenderProduct_Replicator": cv_cam_in_world((0.2, 0.1, 3.0), (0.3, 0.1, -1.2)),
        "RenderProduct_Replicator_01": cv_cam_in_world((-0.3, 0.2, 0.5), (-0.4, 0.2, -1.0)),
    }
    occ = {"RenderProduct_Replicator": {"mug": 0.1, "box": 0.2},
           "RenderProduct_Replicator_01": {"mug": 0.3, "box": 0.8}}  # fmt: skip
    for product, cam in cams.items():
        write_fp_product(frame / product, cam, ids, mapping, occ[product])
    return root, cams, ob


# --------------------------------------------------------------------------------- Real275
def write_real275(root):
    img_dir = root / "split" / "real_test"
    gt_dir = root / "gts" / "real_test"
    model_dir = root / "obj_models" / "real_test"
    split_dir = root / "fixed_split" / "cross_scene_test"
    for d in (gt_dir, model_dir, split_dir):
        d.mkdir(parents=True)
    poses = {}
    for scene, image, scale in ((1, 0, 0.2), (2, 5, 0.3)):
        sdir = img_dir / f"scene_{scene}"
        sdir.mkdir(parents=True, exist_ok=True)
        stem = sdir / f"{image:04d}"
        cv2.imwrite(f"{stem}_color.png", np.full((H, W, 3), 50 + scene, np.uint8))
        cv2.imwrite(f"{stem}_depth.png", depth_png(600))
        ids = np.full((H, W), 255, np.uint8)
        ids[5:25, 5:30] = 1
        ids[25:45, 30:60] = 2
        cv2.imwrite(f"{stem}_mask.png", np.stack([ids] * 3, -1))
        Path_meta = f"{stem}_meta.txt"
        with open(Path_meta, "w") as f:
            f.write("1 1 bottle_a\n2 6 mug_b\n")
        rts = np.stack([np.eye(4)] * 2)
        for i, rv in enumerate(((0.1, 0.2, 0.3), (0.3 * scene, -0.2, 0.1))):
            rts[i, :3, :3] = scale * rot(*rv)
            rts[i, :3, 3] = [0.01 * scene, -0.02, 0.6 + i * 0.2]
            poses[(scene, image, i + 1)] = (rot(*rv), rts[i, :3, 3].copy())
        with open(gt_dir / f"results_real_test_scene_{scene}_{image:04d}.pkl", "wb") as f:
            pickle.dump({"gt_RTs": rts, "gt_class_ids": np.array([1, 6])}, f)
    np.savetxt(model_dir / "mug_b_vertices.txt", [[0.05, 0, 0], [-0.05, 0, 0], [0, 0.02, 0]])
    np.savetxt(model_dir / "bottle_a_vertices.txt", [[0, 0, 0.1], [0, 0, -0.1]])
    (split_dir / "instance_list.txt").write_text(
        "real_test, 1 0, 2 5, 6 mug_b\nreal_test, 2 5, 1 0, 1 bottle_a\n"
    )
    return root, poses
