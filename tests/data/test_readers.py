"""Dataset readers on tiny folders written here from the format specification (EVAL. 10)."""

import json

import cv2
import numpy as np
import pytest
from helpers.dataset_folders import (
    K_BOP,
    PAIR_KW,
    H,
    W,
    box_mask,
    depth_png,
    rot,
    write_bop,
    write_fp,
    write_real275,
)

from o2a_jax.data import skips
from o2a_jax.data.config import DataConfig
from o2a_jax.data.reader_registry import reader_class, reader_names
from o2a_jax.data.readers import BopReader, DatasetLayoutError, PairReader, open_reader
from o2a_jax.data.readers.foundationpose import FoundationPoseReader
from o2a_jax.data.readers.obj import read_obj
from o2a_jax.data.readers.ply import read_ply, write_ply
from o2a_jax.data.readers.real275 import REAL275_K, Real275Reader
from o2a_jax.data.record import validate_pair_record
from o2a_jax.data.record_settings import RecordSettings
from o2a_jax.data.skips import SampleSkipped


# ------------------------------------------------------------------------------------- PLY
def test_ply_ascii_and_binary_round_trip(tmp_path):
    verts = np.random.default_rng(0).normal(size=(7, 3)).astype(np.float32)
    faces = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6]])
    for binary in (True, False):
        path = tmp_path / f"m{binary}.ply"
        write_ply(path, verts, faces, binary=binary)
        mesh = read_ply(path)
        np.testing.assert_allclose(mesh.vertices, verts, rtol=1e-6)
        np.testing.assert_array_equal(mesh.faces, faces)


def test_ply_reads_extra_vertex_properties_little_endian(tmp_path):
    """A BOP-like binary PLY (x y z nx ny nz red green blue + faces) written by hand."""
    path = tmp_path / "obj.ply"
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment test\nelement vertex 2\n"
        "property float x\nproperty float y\nproperty float z\nproperty float nx\n"
        "property float ny\nproperty float nz\nproperty uchar red\nproperty uchar green\n"
        "property uchar blue\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
    )
    row = np.dtype([("p", "<f4", (6,)), ("c", "u1", (3,))])
    verts = np.array([((1, 2, 3, 0, 0, 1), (9, 8, 7)), ((4, 5, 6, 1, 0, 0), (1, 2, 3))], row)
    face = np.array([(3, (0, 1, 1))], np.dtype([("n", "u1"), ("v", "<i4", (3,))]))
    path.write_bytes(header.encode() + verts.tobytes() + face.tobytes())
    mesh = read_ply(path)
    np.testing.assert_array_equal(mesh.vertices, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(mesh.vertex_properties["green"], [8, 2])
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 1]])


@pytest.mark.parametrize("order", ["<", ">"])
def test_ply_with_per_face_texcoord_lists_reads(tmp_path, order):
    """A textured BOP model (T-LESS / YCB-V style): faces carry `vertex_indices` and a 6-float
    `texcoord` list; written by hand, both byte orders, and the ascii equivalent."""
    fmt = {"<": "binary_little_endian", ">": "binary_big_endian"}[order]
    header = (
        f"ply\nformat {fmt} 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
        "property float z\nelement face 2\nproperty list uchar int vertex_indices\n"
        "property list uchar float texcoord\nend_header\n"
    )
    verts = np.array([[0, 0, 0], [10, 0, 0], [0, 20, 0], [0, 0, 30]], order + "f4")
    row = np.dtype([("n", "u1"), ("v", order + "i4", (3,)), ("m", "u1"), ("t", order + "f4", (6,))])
    faces = np.array(
        [(3, (0, 1, 2), 6, (0, 0, 1, 0, 0, 1)), (3, (1, 2, 3), 6, (1, 1, 0, 1, 1, 0))], row
    )
    path = tmp_path / "textured.ply"
    path.write_bytes(header.encode() + verts.tobytes() + faces.tobytes())
    mesh = read_ply(path)
    np.testing.assert_array_equal(mesh.vertices, verts.astype(np.float64))
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [1, 2, 3]])
    ascii_body = "\n".join(" ".join(map(str, v)) for v in verts.tolist())
    ascii_body += "\n3 0 1 2 6 0 0 1 0 0 1\n3 1 2 3 6 1 1 0 1 1 0\n"
    text = tmp_path / "textured_ascii.ply"
    text.write_text(header.replace(fmt, "ascii") + ascii_body)
    np.testing.assert_array_equal(read_ply(text).faces, [[0, 1, 2], [1, 2, 3]])


def test_ply_with_mixed_polygon_faces_is_a_clear_error(tmp_path):
    header = (
        "ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\n"
        "property float y\nproperty float z\nelement face 2\n"
        "property list uchar int vertex_indices\nend_header\n"
    )
    verts = np.zeros((4, 3), "<f4")
    tri = np.array([(3, (0, 1, 2))], np.dtype([("n", "u1"), ("v", "<i4", (3,))]))
    quad = np.array([(4, (0, 1, 2, 3))], np.dtype([("n", "u1"), ("v", "<i4", (4,))]))
    path = tmp_path / "mixed.ply"
    path.write_bytes(header.encode() + verts.tobytes() + tri.tobytes() + quad.tobytes())
    with pytest.raises(ValueError, match=r"mixed\.ply.*vertex_indices"):
        read_ply(path)


def test_obj_faces_are_zero_based_fans_with_every_reference_form(tmp_path):
    """A hand-written OBJ (the NOCS / Real275 mesh format): 1-based `i`, `i/t`, `i//n`,
    `i/t/n` and negative references, a quad split into a fan; normals and groups read past."""
    path = tmp_path / "model.obj"
    path.write_text(
        "# quad and triangle\no model\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvn 0 0 1\n"
        "vt 0 0\nf 1/1/1 2/1/1 3//1 4\nv 0 0 2\nf -1 1/1 2\n"
    )
    mesh = read_obj(path)
    np.testing.assert_array_equal(mesh.vertices[4], [0, 0, 2])
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [0, 2, 3], [4, 0, 1]])
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n")
    with pytest.raises(ValueError, match=r"bad\.obj: line 4: face reference '4' outside the 3"):
        read_obj(bad)
    empty = tmp_path / "points.obj"
    empty.write_text("v 0 0 0\n")
    with pytest.raises(ValueError, match=r"points\.obj: no faces"):
        read_obj(empty)


# ------------------------------------------------------------------------------------- BOP


def _assert_gt_roc_independent(record, ref_view=None):
    """GT ROC of a reader's record vs float64 numpy of evaluation.md §8.2 written here: ref ROC =
    S x + 0.5, query ROC = clip(S inv(T_rel) x_q + 0.5) on the masks (clip rule), S = [[sI, -sc],
    [0, 1]] with c, s from the full-resolution reference cloud when the view is given."""
    S = record["roc_scale"].astype(np.float64)
    s = S[0, 0]
    np.testing.assert_allclose(S[:3, :3], s * np.eye(3), atol=1e-7)
    np.testing.assert_allclose(S[3], [0, 0, 0, 1])
    if ref_view is not None:
        v, u = np.nonzero(ref_view.mask & (ref_view.depth > 0.001))
        z = ref_view.depth[v, u].astype(np.float64)
        pix = np.stack([u, v, np.ones_like(u)], 0).astype(np.float64)
        cloud = (np.linalg.inv(ref_view.K) @ pix * z).T
        lo, hi = cloud.min(0), cloud.max(0)
        assert s == pytest.approx(1.0 / (1.1 * (hi - lo).max()), rel=1e-5)
        np.testing.assert_allclose(S[:3, 3], -s * (hi + lo) / 2, atol=1e-5)
    rm, qm = record["ref_mask"], record["query_mask"]
    assert rm.any() and qm.any()
    x_ref = record["ref_points"][rm].astype(np.float64)
    np.testing.assert_allclose(record["ref_roc"][rm], x_ref * s + S[:3, 3] + 0.5, atol=1e-5)
    x_q = np.c_[record["query_points"][qm].astype(np.float64), np.ones(int(qm.sum()))]
    in_ref = (np.linalg.inv(record["rel_pose"].astype(np.float64)) @ x_q.T).T[:, :3]
    want = np.clip(in_ref * s + S[:3, 3] + 0.5, 0.0, 1.0)
    np.testing.assert_allclose(record["query_roc"][qm], want, atol=1e-5)
    assert not record["query_roc"][~qm].any() and not record["ref_roc"][~rm].any()


@pytest.fixture
def bop_root(tmp_path):
    return write_bop(tmp_path / "lm")


def test_bop_first_view_pairing_and_broken_frame_counted(bop_root):
    reader = BopReader(bop_root, "test", settings=PAIR_KW)
    pairs = [
        tuple((i.scene_dir.name, i.im_id, i.k) for i in reader.pair_instances(j))
        for j in range(len(reader))
    ]
    s1, s2 = "000001", "000002"
    assert pairs == [
        ((s1, 0, 0), (s1, 0, 0)),  # scene 1, object 1: reference = first view, also a query
        ((s1, 0, 0), (s1, 3, 1)),
        ((s1, 0, 0), (s1, 7, 0)),
        ((s1, 3, 0), (s1, 3, 0)),  # scene 1, object 2
        ((s2, 1, 0), (s2, 1, 0)),  # scene 2, object 2
        ((s2, 1, 0), (s2, 2, 0)),
    ]
    assert reader.skips.as_dict() == {skips.ANNOTATION_INVALID: 1}
    ref, query = reader.pair_instances(0)
    assert ref == query and reader.pair_instances(1)[0] != reader.pair_instances(1)[1]


def test_bop_views_poses_depth_scale_masks(bop_root):
    reader = BopReader(bop_root, "test", settings=PAIR_KW)
    ref, query = reader.pair_instances(5)  # scene 2 (depth_scale 0.1), frames 1 and 2
    view = reader.view(query)
    _assert_gt_roc_independent(reader[5], reader.view(ref))
    np.testing.assert_allclose(view.K, np.reshape(K_BOP, (3, 3)))
    np.testing.assert_allclose(view.pose[:3, :3], rot(0.2, 0, 0.1), atol=1e-12)
    np.testing.assert_allclose(view.pose[:3, 3], [-0.004, 0.001, 0.91])
    np.testing.assert_allclose(view.depth, depth_png(8800) * 0.1 / 1000.0, rtol=1e-6)
    np.testing.assert_array_equal(view.mask, box_mask(12, 12, 40, 52) > 0)
    record = reader[5]
    validate_pair_record(record, crop_size=16, max_symmetries=64)
    want_rel = reader.view(query).pose @ np.linalg.inv(reader.view(ref).pose)
    np.testing.assert_allclose(record["rel_pose"], want_rel, atol=1e-6)
    assert record["obj_id"] == 2 and record["diameter"] == pytest.approx(0.08)


def test_bop_models_and_symmetries(bop_root):
    reader = BopReader(bop_root, "test", settings=PAIR_KW)
    np.testing.assert_allclose(reader.model_points(1), [[0.04, 0, 0], [0, 0.08, 0], [0, 0, 0.12]])
    np.testing.assert_allclose(reader.model_points(2), [[0.025] * 3, [-0.025] * 3])
    assert reader[4]["sym_count"] == 63  # continuous symmetry at step 0.05
    assert reader[0]["sym_count"] == 1
    assert set(reader.models_info()) == {1, 2}


def test_bop_corrupt_image_and_wrong_depth_size_raise_skip(bop_root):
    reader = BopReader(bop_root, "test", settings=PAIR_KW)
    (bop_root / "test" / "000001" / "rgb" / "000007.png").write_bytes(b"not a png")
    with pytest.raises(SampleSkipped) as err:
        reader[2]
    assert err.value.reason == skips.IMAGE_UNREADABLE and "000007.png" in err.value.detail
    depth = bop_root / "test" / "000002" / "depth" / "000002.png"
    cv2.imwrite(str(depth), np.zeros((H + 1, W), np.uint16))
    with pytest.raises(SampleSkipped) as err:
        reader[5]
    assert err.value.reason == skips.SHAPE_MISMATCH
    reader[0]  # other samples still read


def test_bop_random_pairing_filters_and_pair_list(bop_root, tmp_path):
    a = BopReader(bop_root, "test", pairing="random_in_scene", seed=3, settings=PAIR_KW)
    b = BopReader(bop_root, "test", pairing="random_in_scene", seed=3, settings=PAIR_KW)
    assert a.pairs == b.pairs and len(a) == 6
    for j in range(len(a)):
        ref, query = a.pair_instances(j)
        assert ref.scene_dir == query.scene_dir and ref.obj_id == query.obj_id
    single = BopReader(bop_root, "test", single_object_only=True, min_bbox_visib=22)
    assert {(i.scene_dir.name, i.im_id) for i in single.instances} == {
        ("000001", 7),  # 24 x 26 visible box
        ("000002", 1),
        ("000002", 2),
    }
    listing = tmp_path / "instance_list.txt"
    listing.write_text("test, 1 0, 1 7, 1\ntest, 2 1, 2 2, 2\ntest, 2 1, 2 9, 2\n")
    listed = BopReader(bop_root, "test", pairing="pair_list", pair_list=listing)
    assert [(r.im_id, q.im_id) for r, q in map(listed.pair_instances, range(2))] == [(0, 7), (1, 2)]
    assert listed.skips.as_dict()[skips.ANNOTATION_INVALID] == 2  # frame 5 and the missing pair


def test_bop_layout_errors_name_the_path(tmp_path):
    with pytest.raises(DatasetLayoutError, match="nowhere"):
        BopReader(tmp_path / "nowhere", "test")
    (tmp_path / "ds" / "test").mkdir(parents=True)
    with pytest.raises(DatasetLayoutError, match="models_info"):
        BopReader(tmp_path / "ds", "test")
    (tmp_path / "ds" / "models_info.json").write_text("{}")
    with pytest.raises(DatasetLayoutError, match="scene_gt.json"):
        BopReader(tmp_path / "ds", "test")


def test_registry_names_the_readers_that_config_and_open_reader_use(bop_root):
    assert reader_names() == ("bop", "foundationpose", "real275")
    classes = [reader_class(name) for name in reader_names()]
    assert classes == [BopReader, FoundationPoseReader, Real275Reader]
    for cls, name in zip(classes, reader_names(), strict=True):
        assert issubclass(cls, PairReader) and cls.name == name
    cfg = DataConfig(source="bop", root=str(bop_root), split="test", crop_size=16,
                     max_symmetries=64, roc_rule="clip", min_query_pixels=10)  # fmt: skip
    reader = open_reader(cfg)
    assert isinstance(reader, BopReader) and len(reader) == 6
    assert reader[1]["query_rgb"].shape == (16, 16, 3)


def test_foundationpose_camera_pose_flip_masks_and_occlusion(tmp_path):
    root, cams, ob = write_fp(tmp_path / "fp")
    reader = FoundationPoseReader(root, settings=PAIR_KW)
    assert [p.name for p in reader.pairs] == ["box", "mug"] and reader.object_names == [
        "box",
        "mug",
    ]
    frame = reader.pairs[1].frame_dir
    view = reader.view(frame, "RenderProduct_Replicator_01", "mug", ob)
    f = W * 20.0 / 30.0
    np.testing.assert_allclose(view.K, [[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
    want = np.linalg.inv(cams["RenderProduct_Replicator_01"]) @ ob
    np.testing.assert_allclose(view.pose, want, atol=1e-9)
    expected_mask = np.zeros((H, W), bool)
    expected_mask[5:30, 10:40] = True
    np.testing.assert_array_equal(view.mask, expected_mask)
    assert view.depth[0, 0] == 0.0 and view.depth[10, 20] == pytest.approx(1.5)
    record = reader[1]
    rel = np.linalg.inv(cams["RenderProduct_Replicator"]) @ cams["RenderProduct_Replicator_01"]
    np.testing.assert_allclose(record["rel_pose"], rel, atol=1e-5)  # the scale cancels
    _assert_gt_roc_independent(record)
    assert record["obj_id"] == 2
    with pytest.raises(SampleSkipped) as err:
        reader[0]  # box: occlusion 0.8 in the reference view
    assert err.value.reason == skips.OCCLUDED


def test_foundationpose_broken_frame_json_counted(tmp_path):
    root, _, _ = write_fp(tmp_path / "fp")
    seg_map = (root / "gso" / "scene_0" / "0" / "000000" / "RenderProduct_Replicator" /
               "instance_segmentation" / "instance_segmentation_mapping_000000.json")  # fmt: skip
    seg_map.write_text("{broken")
    reader = FoundationPoseReader(root)
    assert len(reader) == 0 and reader.skips.as_dict() == {skips.ANNOTATION_INVALID: 1}
    with pytest.raises(DatasetLayoutError, match="states.json"):
        FoundationPoseReader(tmp_path)


def test_foundationpose_object_missing_from_the_segmentation_mapping_is_a_named_skip(tmp_path):
    # no guessed empty mask: the view names the mapping file and the object
    root, _, ob = write_fp(tmp_path / "fp")
    reader = FoundationPoseReader(root, settings=PAIR_KW)
    frame = reader.pairs[1].frame_dir
    product = "RenderProduct_Replicator"
    seg_dir = frame / product / "instance_segmentation"
    seg_map = seg_dir / "instance_segmentation_mapping_000000.json"
    mapping = json.loads(seg_map.read_text())
    seg_map.write_text(json.dumps({k: v for k, v in mapping.items() if "gso_mug" not in v}))
    with pytest.raises(SampleSkipped, match=r"instance_segmentation_mapping_000000\.json.*'mug'"):
        reader.view(frame, product, "mug", ob)


def test_real275_poses_without_scale_masks_depth_and_models(tmp_path):
    root, poses = write_real275(tmp_path / "real275")
    reader = Real275Reader(
        root, "cross_scene_test", allow_missing_models_info=True, settings=PAIR_KW
    )
    assert len(reader) == 2 and reader.object_names == ["bottle_a", "mug_b"]
    view = reader.view(2, 5, "mug_b", 6)
    R, t = poses[(2, 5, 2)]
    np.testing.assert_allclose(view.pose[:3, :3], R, atol=1e-9)
    np.testing.assert_allclose(view.pose[:3, 3], t)
    np.testing.assert_allclose(view.K, REAL275_K)
    np.testing.assert_allclose(view.depth, depth_png(600) / 1000.0, rtol=1e-6)
    want_mask = np.zeros((H, W), bool)
    want_mask[25:45, 30:60] = True
    np.testing.assert_array_equal(view.mask, want_mask)
    record = reader[0]
    _assert_gt_roc_independent(record)
    assert record["obj_id"] == 2
    assert record["diameter"] == pytest.approx(0.1)  # extreme-vertex rule: +-0.05 in x
    np.testing.assert_allclose(reader.model_points(1), [[0, 0, 0.1], [0, 0, -0.1]])
    with pytest.raises(SampleSkipped) as err:
        reader.view(2, 5, "mug_b", 3)  # class id disagrees with the GT file
    assert err.value.reason == skips.ANNOTATION_INVALID


# ------------------------------------------------------------- synthetic -> BOP -> reader
def test_synthetic_bop_export_reads_back_as_the_generator(tmp_path):
    """D1's BOP writer + this reader reproduce the generator's records: scene s image 0 is the
    reference and image 1 the query of synthetic pair s (depth quantised to 0.1 mm)."""
    from o2a_jax.data.synthetic.bop_export import write_bop_dataset
    from o2a_jax.data.synthetic.config import SyntheticConfig
    from o2a_jax.data.synthetic.generator import SyntheticPairSource

    cfg = SyntheticConfig(num_objects=2, num_pairs=2, num_heldout_pairs=1, image_size=64,
                          max_triangles=200, num_distractors=0)  # fmt: skip
    settings = RecordSettings(crop_size=32, max_symmetries=128)
    source = SyntheticPairSource(cfg, "train", settings=settings)
    write_bop_dataset(source, tmp_path / "syn", 2, 3, depth_scale=0.1)
    reader = BopReader(tmp_path / "syn", "train", settings=settings)
    assert len(reader) == 6  # 2 scenes x 3 views, reference = image 0
    for scene in range(2):
        got, want = reader[3 * scene + 1], source[scene]
        ref, query = reader.pair_instances(3 * scene + 1)
        assert (ref.im_id, query.im_id) == (0, 1)
        for name in PAIR_FIELDS_EXACT:
            np.testing.assert_array_equal(got[name], want[name], err_msg=name)
        for name in ("ref_pose", "query_pose", "rel_pose", "sym_transforms"):
            np.testing.assert_allclose(got[name], want[name], atol=1e-6, err_msg=name)
        for name in ("ref_points", "query_points"):  # uint16 depth at 0.1 mm
            np.testing.assert_allclose(got[name], want[name], atol=6e-5, err_msg=name)
        for name in ("ref_roc", "query_roc", "roc_scale"):
            np.testing.assert_allclose(got[name], want[name], atol=2e-3, err_msg=name)


PAIR_FIELDS_EXACT = ("ref_rgb", "ref_mask", "ref_K", "query_rgb", "query_mask", "query_K",
                     "sym_count", "obj_id", "diameter")  # fmt: skip
