"""The official training data as `data.*` keys and the `configs/sd15_official` preset (issue 26
point 2), on BOP and FoundationPose folders written here in the documented layouts.

Protects: `reference_pool="all_views"` draws an OO3D-9D reference from every view of the scene
folder annotating the object, before the query filters, and leaves the queries (the pair count)
as they are; `models_info` names the symmetry / diameter file read, a missing one is a
DatasetLayoutError naming its path; both keys are refused by name where they cannot apply,
members included; the FoundationPose occlusion filter's differences from the official loader
on a folder with each case (the sizes docs/official_recipe.md quotes); the preset opens its
members under one `data.root`.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from helpers.dataset_folders import (
    PAIR_KW,
    H,
    W,
    cv_cam_in_world,
    fp_ob_in_world,
    write_bop,
    write_fp,
    write_fp_product,
)

from o2a_jax.config import ConfigError, apply_overrides
from o2a_jax.data import skips
from o2a_jax.data.config import DataConfig
from o2a_jax.data.readers import DatasetLayoutError, open_reader
from o2a_jax.data.readers.foundationpose import (
    QUERY_PRODUCT,
    REF_PRODUCT,
    FoundationPoseReader,
)
from o2a_jax.data.skips import SampleSkipped
from o2a_jax.data.source_factory import open_source
from o2a_jax.experiment import load_experiment

RECORD = ["crop_size=16", "max_symmetries=64", "roc_rule=clip", "min_query_pixels=10"]
OO3D = ["source=bop", "split=test", "pairing=random_in_scene", "single_object_only=true"]
FLIP_Z = [-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]  # 180 degrees about z, mm
SYMMETRY_FILE = {  # the official file's symmetries: object 1 discrete, object 2 none
    "1": {"diameter": 120.0, "symmetries_discrete": [FLIP_Z]},
    "2": {"diameter": 80.0},
}


def _oo3d(root, big=((1, 7), (2, 1), (2, 2))):
    """`write_bop` (scene 1: image 0 object 1, image 3 objects 2 and 1, image 7 object 1;
    scene 2: images 1, 2 object 2) with a 60 x 60 visible box on the (scene, image) in `big`
    and the official symmetry file beside the BOP one."""
    write_bop(root, broken_frame=False)
    for scene in (1, 2):
        path = root / "test" / f"{scene:06d}" / "scene_gt_info.json"
        infos = json.loads(path.read_text())
        for im, entries in infos.items():
            if (scene, int(im)) in big:
                for entry in entries:
                    entry["bbox_visib"] = [0, 0, 60, 60]
        path.write_text(json.dumps(infos))
    (root / "models_info_with_symmetry.json").write_text(json.dumps(SYMMETRY_FILE))
    return root


def _reader(root, *overrides):
    return open_reader(apply_overrides(DataConfig(), [*RECORD, *OO3D, f"root={root}", *overrides]))


def _views(reader, j):
    """((scene, image, k) of the reference, of the query) of pair j."""
    return tuple((i.scene_dir.name, i.im_id, i.k) for i in reader.pair_instances(j))


def test_all_views_pool_draws_from_every_view_of_the_scene_folder(tmp_path):
    root = _oo3d(tmp_path / "ov9d")
    filters = ["min_bbox_visib=50"]
    filtered = _reader(root, *filters)
    s1, s2 = "000001", "000002"
    queries = [(s1, 7, 0), (s2, 1, 0), (s2, 2, 0)]
    assert [_views(filtered, j)[1] for j in range(len(filtered))] == queries
    assert len(filtered.instances) == 3  # the pool is the queries
    pools = {}
    for seed in range(12):
        reader = _reader(root, *filters, "reference_pool=all_views", f"seed={seed}")
        assert [_views(reader, j)[1] for j in range(len(reader))] == queries  # same N
        for j in range(len(reader)):
            ref, query = reader.pair_instances(j)
            assert (ref.scene_dir, ref.obj_id) == (query.scene_dir, query.obj_id)
            pools.setdefault(query.scene_dir.name, set()).add(_views(reader, j)[0])
    # scene 1, object 1: image 0 (a 20 x 25 box) and image 3 (two objects; k = 1) join the
    # pool though no filter passes them; object 2 of image 3 has no query and stays out
    assert len(reader.instances) == 5
    assert pools == {s1: {(s1, 0, 0), (s1, 3, 1), (s1, 7, 0)}, s2: {(s2, 1, 0), (s2, 2, 0)}}
    assert _views(filtered, 0)[0] == (s1, 7, 0)  # the only filtered view of object 1


def test_models_info_key_names_the_symmetry_file(tmp_path):
    root = _oo3d(tmp_path / "ov9d")
    default, official = _reader(root), _reader(root, "models_info=models_info_with_symmetry.json")
    # scene 1 image 7 (object 1), scene 2 image 1 (object 2) are pairs 1 and 2 of both
    assert [default[j]["sym_count"] for j in (1, 2)] == [1, 63]  # models_eval/models_info.json
    assert [official[j]["sym_count"] for j in (1, 2)] == [2, 1]
    assert official.models_info() == {int(k): v for k, v in SYMMETRY_FILE.items()}
    with pytest.raises(DatasetLayoutError, match=r"ov9d/nowhere\.json"):
        _reader(root, "models_info=nowhere.json")


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        (["reference_pool=scene"], "config key 'reference_pool'"),
        (["reference_pool=all_views", "pairing=first_view"], "DataConfig.reference_pool"),
        (["models_info=/abs/models_info.json"], "DataConfig.models_info"),
        (["models_info=models_info.txt"], "DataConfig.models_info"),
    ],
)
def test_the_keys_are_refused_by_name(tmp_path, overrides, key):
    with pytest.raises(ConfigError, match=key):
        apply_overrides(DataConfig(), [*OO3D, f"root={tmp_path}", *overrides])


@pytest.mark.parametrize(
    ("member", "key"),
    [
        ({"reference_pool": "all_views"}, r"sources\[0\]\.reference_pool"),
        ({"models_info": "models_info.json"}, r"sources\[0\]\.models_info"),
    ],
)
def test_a_foundationpose_member_refuses_the_bop_keys(member, key):
    members = json.dumps([{"source": "foundationpose", "root": "fp", **member}])
    with pytest.raises(ConfigError, match=key):
        apply_overrides(DataConfig(), [f"sources={members}"])


# ------------------------------------------------------------------------ FoundationPose
# frame -> {object: (query ratio, reference ratio)}, None = no row for it in that product's
# box table; "jar"'s frame has no bounding_box_2d_loose files at all
FP_FRAMES = {
    "000000": {"box": (0.2, 0.8), "mug": (0.1, 0.3)},
    "000001": {"can": (0.9, 0.1), "can_lid": (0.1, 0.1)},
    "000002": {"cup": (0.2, None)},
    "000003": {"jar": (0.1, 0.1)},
}
REGIONS = ((slice(5, 30), slice(10, 40)), (slice(30, 45), slice(40, 60)))
OURS_SKIP = {"box": skips.OCCLUDED, "can": skips.OCCLUDED,
             "cup": skips.OBJECT_NOT_VISIBLE, "jar": skips.ANNOTATION_INVALID}  # fmt: skip
# The official loader (dataset/combined_dataset.py, load_dataset) on the same folder: it reads
# the ratios at index time, matches a name as a substring of exactly one prim path ("can" is
# in "gso_can" and "gso_can_lid": no ratio) and keeps a pair unless both views have a ratio
# and one exceeds 0.5: it leaves out box and trains on the other five.
OFFICIAL_PAIRS = ["can", "can_lid", "cup", "jar", "mug"]


def _fp_cases(root):
    sub = root / "gso" / "scene_0" / "0"
    sub.mkdir(parents=True)
    ob = fp_ob_in_world().T.reshape(-1).tolist()
    names = sorted(n for objs in FP_FRAMES.values() for n in objs)
    states = {"objects": {n: {"transform_matrix_world": ob, "scale": [0.5] * 3} for n in names}}
    (sub / "states.json").write_text(json.dumps(states))
    cams = {
        QUERY_PRODUCT: cv_cam_in_world((0.2, 0.1, 3.0), (0.3, 0.1, -1.2)),
        REF_PRODUCT: cv_cam_in_world((-0.3, 0.2, 0.5), (-0.4, 0.2, -1.0)),
    }
    for frame, objects in FP_FRAMES.items():
        ids = np.zeros((H, W), np.int64)
        mapping = {"0": "BACKGROUND", "1": "UNLABELLED"}
        for i, (name, region) in enumerate(zip(objects, REGIONS, strict=False)):
            ids[region] = i + 2
            mapping[str(i + 2)] = f"/World/objects/gso_{name}/mesh"
        for view, product in enumerate((QUERY_PRODUCT, REF_PRODUCT)):
            ratios = {n: r[view] for n, r in objects.items() if r[view] is not None}
            write_fp_product(sub / frame / product, cams[product], ids, mapping, ratios)
    for product in (QUERY_PRODUCT, REF_PRODUCT):
        shutil.rmtree(sub / "000003" / product / "bounding_box_2d_loose")
    return root


def test_foundationpose_occlusion_filter_against_the_official_loader(tmp_path):
    reader = FoundationPoseReader(_fp_cases(tmp_path / "fp"), settings=PAIR_KW)
    names = [p.name for p in reader.pairs]
    assert names == ["box", "mug", "can", "can_lid", "cup", "jar"]
    trained, skipped = [], {}
    for j, name in enumerate(names):
        try:
            reader[j]
            trained.append(name)
        except SampleSkipped as err:
            skipped[name] = err.reason
    assert skipped == OURS_SKIP and trained == ["mug", "can_lid"]
    # the sizes docs/official_recipe.md states: N counts one pair more (box, skipped at read
    # time), and three pairs the official loader trains on are skipped here
    assert len(reader) - len(OFFICIAL_PAIRS) == 1
    assert sorted(set(OFFICIAL_PAIRS) - set(trained)) == ["can", "cup", "jar"]


# ---------------------------------------------------------------------------------- preset
def test_the_official_preset_opens_its_mix_under_one_data_root(tmp_path):
    data = tmp_path / "data"
    oo3d = _oo3d(data / "ov9d")
    (oo3d / "test").rename(oo3d / "train")
    write_fp(data)
    _, cfg = load_experiment("sd15_official")
    members = [(m.source, m.root, m.name) for m in cfg.data.sources]
    assert members == [("bop", "ov9d", "oo3d-9d"), ("foundationpose", ".", "gso+objaverse")]
    oo3d_member = cfg.data.sources[0]
    assert (oo3d_member.split, oo3d_member.pairing, oo3d_member.reference_pool) == (
        "train",
        "random_in_scene",
        "all_views",
    )
    assert (oo3d_member.single_object_only, oo3d_member.min_bbox_visib) == (True, 50)
    assert oo3d_member.models_info == "models_info_with_symmetry.json"
    with pytest.raises(DatasetLayoutError, match="folder holding ov9d"):
        open_source(cfg.data)  # the placeholder root, named
    source = open_source(apply_overrides(cfg, [f"data.root={data}"]).data)
    assert source.counts == {"oo3d-9d": 3, "gso+objaverse": 2}
    # scene 1 image 7 (object 1: the official file's flip), scene 2 image 1 (object 2: none)
    assert [source[j]["sym_count"] for j in (0, 1)] == [2, 1]
    assert source[0]["query_rgb"].shape == (192, 192, 3)
    with pytest.raises(SampleSkipped, match=skips.OCCLUDED):
        source[3]  # gso box, occluded in the reference view
