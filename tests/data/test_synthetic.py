"""The synthetic pair source: determinism, split disjointness, record validity, ROC geometry,
recorded symmetries, and the BOP export."""

import dataclasses
import json

import cv2
import numpy as np
import pytest

from o2a_jax.config import ConfigError
from o2a_jax.data.config import DataConfig
from o2a_jax.data.record import validate_pair_record
from o2a_jax.data.record_settings import RecordSettings
from o2a_jax.data.synthetic.bop_export import write_bop_dataset
from o2a_jax.data.synthetic.config import SyntheticConfig
from o2a_jax.data.synthetic.generator import SyntheticPairSource
from o2a_jax.data.synthetic.objects import SYMMETRIC_KINDS, make_object
from o2a_jax.data.synthetic.scenes import WORLD_UP, look_at
from o2a_jax.geometry.symmetry import symmetry_transforms

SETTINGS = RecordSettings(crop_size=64)
SMALL = SyntheticConfig(
    seed=3,
    num_objects=8,
    image_size=128,
    max_triangles=800,
    num_pairs=50,
    num_heldout_pairs=20,
    min_visible_pixels=100,
)


@pytest.fixture(scope="module")
def train():
    return SyntheticPairSource(SMALL, "train", settings=SETTINGS)


def test_config_rejects_bad_values_and_splits_are_disjoint():
    with pytest.raises(ConfigError, match="heldout_fraction"):
        SyntheticConfig(heldout_fraction=1.0)
    with pytest.raises(ConfigError, match="heldout_ids"):
        SyntheticConfig(num_objects=4, heldout_ids=(5,))
    with pytest.raises(ConfigError, match="max_symmetries"):  # 315 transforms per continuous
        SyntheticPairSource(SyntheticConfig(), settings=RecordSettings(max_sym_disc_step=0.01))
    with pytest.raises(ConfigError, match="DataConfig.max_symmetries"):  # caught in the config
        DataConfig(max_sym_disc_step=0.01)
    cfg = SyntheticConfig(num_objects=10, heldout_fraction=0.3)
    tr, ho = cfg.split_ids("train"), cfg.split_ids("heldout")
    assert set(tr).isdisjoint(ho) and sorted(tr + ho) == list(range(1, 11)) and len(ho) == 3
    explicit = SyntheticConfig(num_objects=5, heldout_ids=(2, 4))
    assert explicit.split_ids("heldout") == (2, 4) and explicit.split_ids("train") == (1, 3, 5)


def test_same_index_gives_identical_records_and_different_indices_differ(train):
    a, b = train[5], SyntheticPairSource(SMALL, "train", settings=SETTINGS)[5]
    assert all(np.array_equal(a[k], b[k]) for k in a)
    c = train[6]
    assert not np.array_equal(a["query_pose"], c["query_pose"])
    assert not np.array_equal(a["query_rgb"], c["query_rgb"])
    with pytest.raises(IndexError):
        train[len(train)]


def test_records_validate_and_held_out_objects_never_appear_in_training(train):
    held = SyntheticPairSource(SMALL, "heldout", settings=SETTINGS)
    assert set(train.object_ids).isdisjoint(held.object_ids)
    for source, n in ((train, 6), (held, 4)):
        for i in range(n):
            rec = source[i]
            validate_pair_record(rec, crop_size=64, max_symmetries=SETTINGS.max_symmetries)
            assert int(rec["obj_id"]) in source.object_ids
            assert rec["query_mask"].sum() > 0 and rec["ref_mask"].sum() > 0
    with pytest.raises(ValueError, match="not in split"):
        held.object(train.object_ids[0])
    assert set(held.models_info()) == {str(i) for i in held.object_ids}


def test_query_roc_maps_back_through_the_relative_pose_onto_the_object_surface(train):
    for i in range(4):
        rec = train[i]
        S = rec["roc_scale"].astype(np.float64)
        m = rec["query_mask"]
        # ROC -> reference camera (float64, independent of the geometry module).
        roc = rec["query_roc"][m].astype(np.float64)
        p_ref = (np.linalg.inv(S) @ np.c_[roc - 0.5, np.ones(len(roc))].T).T[:, :3]
        T = rec["rel_pose"].astype(np.float64)
        p_query = p_ref @ T[:3, :3].T + T[:3, 3]
        np.testing.assert_allclose(p_query, rec["query_points"][m], atol=2e-5)
        # ... and the query points lie on the object's surface (model frame).
        Tq = rec["query_pose"].astype(np.float64)
        model = (rec["query_points"][m].astype(np.float64) - Tq[:3, 3]) @ Tq[:3, :3]
        surface = train.model_points(int(rec["obj_id"]), 20000).astype(np.float64)
        d2 = ((model[::7, None, :] - surface[None]) ** 2).sum(-1).min(1)
        assert np.sqrt(d2.max()) < 0.03 * float(rec["diameter"])
        # Reference ROC is S x + 0.5 of the reference points.
        mr = rec["ref_mask"]
        pr = rec["ref_points"][mr].astype(np.float64)
        np.testing.assert_allclose(rec["ref_roc"][mr], pr * S[0, 0] + S[:3, 3] + 0.5, atol=1e-5)


def test_views_differ_by_large_angles_and_objects_lie_in_the_size_range(train):
    for i in range(6):
        rec = train[i]
        eyes = [-(T[:3, :3].T @ T[:3, 3]) for T in (rec["ref_pose"], rec["query_pose"])]
        cos = eyes[0] @ eyes[1] / np.linalg.norm(eyes[0]) / np.linalg.norm(eyes[1])
        angle = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        assert SMALL.view_angle_min_deg - 0.01 <= angle <= SMALL.view_angle_max_deg + 0.01
        assert SMALL.diameter_min * 0.999 <= rec["diameter"] <= SMALL.diameter_max * 1.001


def test_depth_noise_perturbs_only_object_depth_by_the_configured_std():
    noisy_cfg = dataclasses.replace(SMALL, depth_noise_std=0.002)
    clean = SyntheticPairSource(SMALL, settings=SETTINGS).generate(1).ref.view
    noisy = SyntheticPairSource(noisy_cfg, settings=SETTINGS).generate(1).ref.view
    np.testing.assert_array_equal(clean.pose, noisy.pose)
    fg = clean.depth > 0
    np.testing.assert_array_equal(fg, noisy.depth > 0)
    diff = (noisy.depth - clean.depth)[fg]
    assert 0.0015 < diff.std() < 0.0025


def _max_nn_distance(a: np.ndarray, b: np.ndarray) -> tuple[float, np.ndarray]:
    """Largest distance from a point of `a` to its nearest point of `b`, and the nearest ids."""
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None] - 2 * a @ b.T
    idx = d2.argmin(1)
    return float(np.sqrt(max(d2[np.arange(len(a)), idx].max(), 0.0))), idx


def _segment_distance(p, a, b):
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-30), 0, 1)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def _max_surface_distance(points: np.ndarray, v: np.ndarray, f: np.ndarray) -> float:
    """Largest distance from `points` (P, 3) to the triangle mesh (v, f) (exact, brute force)."""
    a, b, c = v[f[:, 0]][None], v[f[:, 1]][None], v[f[:, 2]][None]
    p = points[:, None, :]
    n = np.cross(b - a, c - a)
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-30)
    h = ((p - a) * n).sum(-1)
    q = p - h[..., None] * n  # projection onto the plane; inside if on the inner side of edges
    inside = np.ones(h.shape, bool)
    for x, y in ((a, b), (b, c), (c, a)):
        inside &= (np.cross(y - x, q - x) * n).sum(-1) >= 0
    d = np.minimum.reduce([_segment_distance(p, a, b), _segment_distance(p, b, c),
                           _segment_distance(p, c, a)])  # fmt: skip
    d = np.where(inside, np.abs(h), d)
    return float(d.min(1).max())


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_recorded_symmetries_map_each_symmetric_mesh_and_its_colours_onto_itself():
    cfg = SyntheticConfig(seed=11, num_objects=24, symmetric_fraction=1.0, max_triangles=600)
    objs = [make_object(cfg, i) for i in range(1, 25)]
    kinds = {o.kind for o in objs}
    assert {"prism_nfold", "lathe_sym", "box_2fold"} <= kinds <= set(SYMMETRIC_KINDS)
    assert any(np.abs(o.mesh.vertices.mean(0)).max() > 1e-3 for o in objs)  # shifted origins
    for obj in objs:
        info, mesh = obj.models_info, obj.mesh
        v = mesh.vertices.astype(np.float64)
        syms, count = symmetry_transforms(info, max_sym_disc_step=0.05, unit_scale=1e-3)
        assert count > 1, obj.kind
        if "symmetries_continuous" in info:
            # Any rotation about the recorded axis keeps the vertices on the surface, up to the
            # sag of the angular tessellation; the appearance is constant on each ring (same
            # height along and distance from the recorded axis).
            for T in syms[1:count:7].astype(np.float64):
                moved = v @ T[:3, :3].T + T[:3, 3]
                assert _max_surface_distance(moved, v, mesh.faces) < 0.01 * obj.diameter_m
            axis = np.asarray(info["symmetries_continuous"][0]["axis"], np.float64)
            rel = v - np.asarray(info["symmetries_continuous"][0]["offset"]) * 1e-3
            height = rel @ axis
            radius = np.linalg.norm(rel - height[:, None] * axis, axis=1)
            rings = np.unique(np.round(np.c_[height, radius], 6), axis=0, return_inverse=True)[1]
            if mesh.texture is not None:  # rows of the texture only, v constant per ring
                assert np.all(mesh.texture == mesh.texture[:, :1])
                values = mesh.uvs[:, 1:]
            else:
                values = mesh.vertex_colors
            for ring in np.unique(rings):
                assert np.ptp(values[rings.ravel() == ring], axis=0).max() < 1e-5, obj.kind
            continue
        # Discrete: every recorded transform maps each vertex onto a vertex of the same colour.
        for T in syms[1:count].astype(np.float64):
            dist, idx = _max_nn_distance(v @ T[:3, :3].T + T[:3, 3], v)
            assert dist < 1e-6, (obj.kind, dist)
            np.testing.assert_allclose(mesh.vertex_colors[idx], mesh.vertex_colors, atol=1e-5)
        # A rotation that is not recorded (half the smallest step, same axis) moves the mesh.
        first = np.asarray(info["symmetries_discrete"][0], np.float64).reshape(4, 4)
        centre = np.linalg.lstsq(np.eye(3) - first[:3, :3], first[:3, 3] * 1e-3, rcond=None)[0]
        R = _rot_z(np.pi / count)
        assert (
            _max_surface_distance((v - centre) @ R.T + centre, v, mesh.faces)
            > 1e-3 * obj.diameter_m
        )


def test_bop_export_round_trips_views_poses_depth_and_models(train, tmp_path):
    split = write_bop_dataset(train, tmp_path, num_scenes=2, views_per_scene=3)
    info = json.loads((tmp_path / "models" / "models_info.json").read_text())
    assert info == json.loads(json.dumps(train.models_info()))
    for s in range(2):
        pair = train.generate(s)
        scene = split / f"{s:06d}"
        cams = json.loads((scene / "scene_camera.json").read_text())
        gts = json.loads((scene / "scene_gt.json").read_text())
        infos = json.loads((scene / "scene_gt_info.json").read_text())
        assert sorted(cams) == ["0", "1", "2"]
        for im, rv in ((0, pair.ref), (1, pair.query)):
            view, gt, cam = rv.view, gts[str(im)][0], cams[str(im)]
            assert gt["obj_id"] == pair.scene.target.obj_id
            np.testing.assert_allclose(np.reshape(gt["cam_R_m2c"], (3, 3)), view.pose[:3, :3])
            np.testing.assert_allclose(np.asarray(gt["cam_t_m2c"]) * 1e-3, view.pose[:3, 3])
            np.testing.assert_allclose(np.reshape(cam["cam_K"], (3, 3)), view.K)
            rgb = cv2.imread(str(scene / "rgb" / f"{im:06d}.png"))[:, :, ::-1]
            np.testing.assert_array_equal(rgb, view.rgb)
            raw = cv2.imread(str(scene / "depth" / f"{im:06d}.png"), cv2.IMREAD_UNCHANGED)
            assert raw.dtype == np.uint16
            depth_m = raw * cam["depth_scale"] / 1000.0
            assert np.abs(depth_m - view.depth).max() <= 0.5 * cam["depth_scale"] / 1000 + 1e-7
            visib = cv2.imread(str(scene / "mask_visib" / f"{im:06d}_000000.png"), 0) == 255
            full = cv2.imread(str(scene / "mask" / f"{im:06d}_000000.png"), 0) == 255
            np.testing.assert_array_equal(visib, view.mask)
            assert np.all(full[visib])
            entry = infos[str(im)][0]
            assert entry["px_count_visib"] == view.mask.sum()
            assert entry["px_count_all"] == full.sum()
            assert entry["visib_fract"] == pytest.approx(visib.sum() / full.sum())
    header = (tmp_path / "models" / f"obj_{train.object_ids[0]:06d}.ply").read_bytes()[:400]
    mesh = train.object_model(train.object_ids[0])
    assert f"element vertex {mesh.vertices.shape[0]}".encode() in header
    assert f"element face {mesh.num_faces}".encode() in header


def test_object_info_is_one_instance_per_object_with_the_objects_symmetries(train):
    sym_id = next(i for i in train.object_ids if train.object(i).kind in SYMMETRIC_KINDS)
    info = train.object_info(sym_id)
    assert train.object_info(sym_id) is info  # its symmetry cache lives as long as the source
    assert info.models_info is train.object(sym_id).models_info
    syms, count = info.symmetries(SETTINGS.max_symmetries, SETTINGS.max_sym_disc_step)
    want, want_count = symmetry_transforms(
        train.object(sym_id).models_info,
        max_sym_disc_step=SETTINGS.max_sym_disc_step,
        max_count=SETTINGS.max_symmetries,
    )
    np.testing.assert_array_equal(syms, want)
    assert count == want_count > 1


def _rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def test_look_at_zero_roll_is_the_upright_camera_and_roll_turns_it_about_the_optical_axis():
    eye, target = np.array([1.5, -0.7, 0.9]), np.array([0.02, 0.01, -0.03])
    upright = look_at(eye, target, 0.0)
    R = upright[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)
    np.testing.assert_allclose(upright[:3, :3] @ eye + upright[:3, 3], 0.0, atol=1e-12)
    forward = (target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(R[2], forward, atol=1e-12)  # target on the optical axis
    assert abs(R[0] @ WORLD_UP) < 1e-12  # image x axis horizontal
    assert R[1] @ WORLD_UP < 0  # world up points up in the image (camera y is down)
    for roll_deg in (-170.0, -30.0, 12.5, 90.0):
        rolled = look_at(eye, target, np.deg2rad(roll_deg))[:3, :3]
        delta = rolled @ R.T  # camera-to-camera rotation: a rotation about the optical axis
        assert np.isclose(_rotation_deg(delta), abs(roll_deg), atol=1e-6)
        np.testing.assert_allclose(delta[2], [0.0, 0.0, 1.0], atol=1e-12)
    straight_down = look_at(np.array([0.0, 0.0, 2.0]), np.zeros(3), 0.0)[:3, :3]
    assert np.all(np.isfinite(straight_down)) and np.isclose(np.linalg.det(straight_down), 1.0)


def test_inplane_and_view_angle_limits_bound_the_relative_rotation():
    """Zero roll and zero view change leave only the aim jitter: <= 2 atan(0.1 sqrt(3) / 1.6)."""
    still = dataclasses.replace(
        SMALL, inplane_max_deg=0.0, view_angle_min_deg=0.0, view_angle_max_deg=0.0
    )
    free = dataclasses.replace(SMALL, inplane_max_deg=180.0)
    bound = 2.0 * np.degrees(np.arctan(0.1 * np.sqrt(3.0) / SMALL.distance_min))
    angles = {}
    for name, cfg in (("still", still), ("free", free)):
        source = SyntheticPairSource(cfg, "train", settings=SETTINGS)
        angles[name] = [
            _rotation_deg(rec["rel_pose"][:3, :3].astype(np.float64))
            for rec in (source[i] for i in range(8))
        ]
    assert max(angles["still"]) <= bound + 0.01
    assert np.mean(angles["free"]) > 3 * bound  # the roll knob is what limits the rotation
