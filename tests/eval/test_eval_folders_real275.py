"""Real275 folders (NOCS layout, docs/evaluation.md §10.4-10.5, written by hand in
tests/helpers/dataset_folders.write_real275) through the evaluation (issue 25 point 7).

Protects: a pair-list line that cannot be parsed is a failure row counted in index_skips (its
query's ids where readable), never a vanished pair, and one without a listed model name is
counted apart, never a table row of a made-up object; a GT pose that puts the model at or
behind the camera is a counted failure row; vertices files with two columns, models_info keyed
by position or not a dict are refused naming the file; a reflected or non-uniformly scaled
`gt_RTs` is refused naming the GT file and field (the scale removal would have turned the
reflection into a proper rotation); a missing models_info.json is an error, and with
`--allow-missing-models-info` a deviation written into results.json and report.md; with several
pair lists and no `fixed_split/cross_scene_test`, `--pair-list` must choose.
"""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
from helpers.eval_helpers import REAL275_INFO, evaluate_folder, real275_folder

from o2a_jax.data.readers import DatasetLayoutError
from o2a_jax.data.record_settings import RecordSettings
from o2a_jax.data.skips import UNATTRIBUTED_LINE
from o2a_jax.eval import reports
from o2a_jax.eval.protocols import get_protocol
from o2a_jax.eval.sources import DatasetOptions, open_dataset_source
from o2a_jax.geometry.pose import remove_scale

KW = RecordSettings(crop_size=16, max_symmetries=128, roc_rule="clip", min_query_pixels=1)
PROTOCOL = get_protocol("real275")


def _edit_gt(root, scene, image, change):
    path = root / "gts" / "real_test" / f"results_real_test_scene_{scene}_{image:04d}.pkl"
    gts = pickle.loads(path.read_bytes())
    change(gts["gt_RTs"])
    path.write_bytes(pickle.dumps(gts))
    return path


def test_unparseable_pair_list_lines_are_counted_failure_rows(tmp_path):
    root = real275_folder(tmp_path)
    listing = root / "fixed_split" / "cross_scene_test" / "instance_list.txt"
    listing.write_text(listing.read_text() + "real_test, 1 0, 2 5\nreal_test, x 0, 2 5, 6 mug_b\n")
    summary, saved = evaluate_folder("real275", root, tmp_path / "out")
    assert summary["num_pairs"] == 3 and summary["num_scored"] == 2
    # Line 3 names no model: counted apart, not a row of an invented object 0.
    assert saved["summary"]["index_skips"] == {"annotation_invalid": 1, UNATTRIBUTED_LINE: 1}
    (failed,) = [p for p in saved["pairs"] if not p["scored"]]
    assert failed["failure"] == "index: annotation_invalid"
    assert (failed["scene_id"], failed["im_id"], failed["obj_id"]) == (2, 5, 2)
    assert f"{listing}: line 4 " in failed["failure_detail"]
    labels = [row["label"] for row in saved["summary"]["table"]["rows"]]
    assert labels == [PROTOCOL.object_name(1), PROTOCOL.object_name(2)]  # the two real objects
    assert "left out while indexing" in (tmp_path / "out" / reports.REPORT_MD).read_text()


def test_reflected_and_non_uniform_gt_rts_are_refused_naming_the_file(tmp_path):
    root = real275_folder(tmp_path)

    def reflect(rts):  # the mug in scene 2 image 5: query of pair 0
        rts[1, :3, :3] = rts[1, :3, :3] @ np.diag([1.0, 1.0, -1.0])

    def stretch(rts):  # the bottle in scene 1 image 0: query of pair 1
        rts[0, :3, :3] = rts[0, :3, :3] @ np.diag([1.0, 1.0, 1.3])

    reflected = _edit_gt(root, 2, 5, reflect)
    stretched = _edit_gt(root, 1, 0, stretch)
    bad = pickle.loads(reflected.read_bytes())["gt_RTs"][1]
    assert np.linalg.det(np.asarray(remove_scale(bad))[:3, :3]) > 0  # the old silent flip
    source, _ = open_dataset_source(PROTOCOL, root, settings=KW)
    assert len(source) == 0
    details = {(f.meta.scene_id, f.meta.im_id): f.detail for f in source.failed_targets}
    assert f"{reflected}: gt_RTs[1] (mug_b): det of the 3x3 block" in details[(2, 5)]
    assert "a reflection" in details[(2, 5)]
    assert f"{stretched}: gt_RTs[0] (bottle_a): not orthonormal" in details[(1, 0)]
    assert "non-uniform scale" in details[(1, 0)]
    assert source.skips.as_dict() == {"annotation_invalid": 2}


def test_missing_models_info_is_an_error_or_a_reported_deviation(tmp_path):
    root = real275_folder(tmp_path, info=False)
    with pytest.raises(DatasetLayoutError, match=r"models_info\.json: missing; .*--allow-missing"):
        open_dataset_source(PROTOCOL, root, settings=KW)
    options = DatasetOptions(allow_missing_models_info=True)
    summary, saved = evaluate_folder("real275", root, tmp_path / "out", options=options)
    notes = saved["summary"]["protocol_notes"]
    deviation = [n for n in notes if "models_info.json missing" in n]
    assert len(deviation) == 1 and "6 extreme vertices" in deviation[0]
    assert deviation[0] in (tmp_path / "out" / reports.REPORT_MD).read_text()
    diameters = {p["obj_id"]: p["diameter_m"] for p in saved["pairs"]}
    assert diameters == {1: pytest.approx(0.2), 2: pytest.approx(0.1)}  # extreme vertices


def test_a_bad_models_info_diameter_names_file_and_object(tmp_path):
    root = real275_folder(tmp_path)
    info = root / "obj_models" / "real_test" / "models_info.json"
    info.write_text(json.dumps({**REAL275_INFO, "mug_b": {"diameter": "big"}}))
    with pytest.raises(DatasetLayoutError, match=r"models_info\.json: object 'mug_b': diameter"):
        open_dataset_source(PROTOCOL, root, settings=KW)


def test_several_pair_lists_need_pair_list_to_choose(tmp_path):
    root = real275_folder(tmp_path)
    split = root / "fixed_split"
    (split / "cross_scene_test").rename(split / "a_split")
    (split / "b_split").mkdir()
    (split / "b_split" / "instance_list.txt").write_text("real_test, 1 0, 2 5, 1 bottle_a\n")
    with pytest.raises(ValueError, match=r"several pair lists .*a_split.*b_split.*--pair-list"):
        open_dataset_source(PROTOCOL, root, settings=KW)
    options = DatasetOptions(pair_list="fixed_split/b_split/instance_list.txt")
    source, _ = open_dataset_source(PROTOCOL, root, settings=KW, options=options)
    assert [source.meta(i).scene_id for i in range(len(source))] == [2]
    with pytest.raises(FileNotFoundError, match="--pair-list: nowhere.txt"):
        open_dataset_source(
            PROTOCOL, root, settings=KW, options=DatasetOptions(pair_list="nowhere.txt")
        )


def test_a_gt_pose_behind_the_camera_is_a_counted_failure_row(tmp_path):
    root = real275_folder(tmp_path)

    def onto_the_camera_plane(rts):  # the mug (query of pair 0): its +-5 cm ends straddle z = 0
        rts[1, 2, 3] = 0.0

    gt = _edit_gt(root, 2, 5, onto_the_camera_plane)
    summary, saved = evaluate_folder("real275", root, tmp_path / "out")
    assert summary["num_pairs"] == 2 and summary["num_scored"] == 1
    assert saved["summary"]["index_skips"] == {"annotation_invalid": 1}
    (failed,) = [p for p in saved["pairs"] if not p["scored"]]
    assert (failed["scene_id"], failed["im_id"], failed["obj_id"]) == (2, 5, 2)
    assert (
        f"{gt}: gt_RTs[1] (mug_b): puts model points at or behind the camera"
        in (failed["failure_detail"])
    )


def test_vertices_and_models_info_that_cannot_be_read_as_such_are_named(tmp_path):
    root = real275_folder(tmp_path)
    models = root / "obj_models" / "real_test"
    info = models / "models_info.json"
    by_position = {"1": REAL275_INFO["bottle_a"], "2": REAL275_INFO["mug_b"]}
    info.write_text(json.dumps(by_position))
    with pytest.raises(
        DatasetLayoutError, match=r"models_info\.json: no entry for model 'bottle_a'"
    ):
        open_dataset_source(PROTOCOL, root, settings=KW)
    info.write_text(json.dumps([REAL275_INFO["bottle_a"], REAL275_INFO["mug_b"]]))
    with pytest.raises(DatasetLayoutError, match=r"models_info\.json: expected an object keyed"):
        open_dataset_source(PROTOCOL, root, settings=KW)
    info.write_text(json.dumps(REAL275_INFO))
    vertices = models / "mug_b_vertices.txt"
    np.savetxt(vertices, [[0.05, 0], [-0.05, 0], [0, 0.02]])  # 6 numbers: once read as 2 x 3
    with pytest.raises(DatasetLayoutError, match=r"mug_b_vertices\.txt: expected model points "
                       r"of shape \(N, 3\), N >= 1, got \(3, 2\)"):  # fmt: skip
        open_dataset_source(PROTOCOL, root, settings=KW)
