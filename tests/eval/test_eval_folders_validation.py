"""Annotations are validated when a dataset is opened (issue 25 point 4), on BOP folders written
by hand (tests/test_eval_folders_targets.write_bop_folder), then damaged one field at a time.

Protects: a reflected or sheared `cam_R_m2c` (which the metrics refuse) and a `cam_K` with
fx = 0 (which the pair builder refuses) are counted skips of that instance / frame naming file,
image and field, and the run completes with them as failure rows (no late crash after the
predictions); a diameter of 0, negative, non-finite or "big", and a malformed symmetry entry
stop the run at open time naming models_info.json, the object and the field; a short ascii PLY
row names the file and row; model points that are NaN, empty or a single point stop the run
at open naming the PLY (even with --accept-unit-mismatch); a GT pose that puts the model at or
behind the camera is a counted failure row naming file, image, annotation and fields (MSPD
would refuse it after the predictions); an out-of-range visib_fract is a counted skip naming
scene_gt_info.json; a non-integer obj_id is a counted skip without a failure row under a
guessed id.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers.bop_folders import KW, REF_BOX, REF_T, instance, write_bop_folder
from helpers.eval_helpers import evaluate_folder

from o2a_jax.data.readers import DatasetLayoutError
from o2a_jax.data.readers.ply import write_ply
from o2a_jax.eval.protocols import get_protocol
from o2a_jax.eval.sources import DatasetOptions, open_dataset_source
from o2a_jax.metrics.arrays import check_rotations

FRAMES = {
    (1, 0): [instance(1, REF_BOX, REF_T)],
    (1, 2): [instance(1, REF_BOX, REF_T), instance(2, (8, 30, 40, 60), (0, 0, 760))],
    (1, 3): [instance(1, REF_BOX, REF_T)],
    (1, 5): [instance(2, (8, 30, 40, 60), (0, 0, 760))],
}
REFLECTION = np.diag([1.0, 1.0, -1.0])
SHEAR = np.array([[1.0, 0.05, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def _edit(path, change):
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def _failures(saved):
    return {
        (p["im_id"], p["obj_id"]): p["failure_detail"] for p in saved["pairs"] if not p["scored"]
    }


def test_reflected_and_sheared_rotations_are_counted_failures_not_late_crashes(tmp_path):
    for R in (REFLECTION, SHEAR):  # what scoring would refuse after the predictions
        with pytest.raises(ValueError, match="not a proper rotation"):
            check_rotations(R[None], "pose_gt")
    root = write_bop_folder(tmp_path / "lm", FRAMES)
    gt = root / "test" / "000001" / "scene_gt.json"

    def damage(d):
        d["3"][0]["cam_R_m2c"] = REFLECTION.reshape(-1).tolist()
        d["2"][1]["cam_R_m2c"] = SHEAR.reshape(-1).tolist()

    _edit(gt, damage)
    summary, saved = evaluate_folder("linemod", root, tmp_path / "out")
    assert summary["num_pairs"] == 5 and summary["num_scored"] == 3
    assert summary["failed_by_reason"] == {"index: annotation_invalid": 2}
    failed = _failures(saved)
    assert f"{gt} image 3 annotation 0: cam_R_m2c: a reflection" in failed[(3, 1)]
    assert f"{gt} image 2 annotation 1: cam_R_m2c: not orthonormal" in failed[(2, 2)]
    assert saved["summary"]["index_skips"] == {"annotation_invalid": 2}


def test_a_zero_focal_length_skips_its_frame_naming_scene_camera(tmp_path):
    root = write_bop_folder(tmp_path / "lm", FRAMES)
    cams = root / "test" / "000001" / "scene_camera.json"
    _edit(cams, lambda d: d["2"].__setitem__("cam_K", [0.0, 0, 32, 0, 510, 24, 0, 0, 1]))
    summary, saved = evaluate_folder("linemod", root, tmp_path / "out")
    assert summary["num_pairs"] == 5 and summary["failed_by_reason"] == {
        "index: annotation_invalid": 2
    }
    failed = _failures(saved)
    assert set(failed) == {(2, 1), (2, 2)}
    assert f"{cams} image 2: cam_K: expected fx = K[0,0] > 0" in failed[(2, 1)]


@pytest.mark.parametrize(
    ("diameter", "expected"),
    [
        (0.0, "expected a positive number, got 0.0"),
        (-80.0, "expected a positive number, got -80.0"),
        (float("inf"), "expected a positive number, got inf"),
        ("big", "expected a number in mm, got 'big'"),
        (True, "expected a number in mm, got True"),
    ],
)
def test_a_bad_diameter_stops_at_open_naming_file_object_and_field(tmp_path, diameter, expected):
    root = write_bop_folder(tmp_path / "lm", FRAMES)
    info = root / "models_eval" / "models_info.json"
    _edit(info, lambda d: d["2"].__setitem__("diameter", diameter))
    with pytest.raises(DatasetLayoutError) as err:
        open_dataset_source(get_protocol("linemod"), root, settings=KW)
    assert f"{info}: object 2: diameter: {expected}" in str(err.value)


def test_a_malformed_symmetry_stops_at_open_naming_file_and_object(tmp_path):
    root = write_bop_folder(tmp_path / "lm", FRAMES)
    info = root / "models_eval" / "models_info.json"
    _edit(info, lambda d: d["1"].__setitem__("symmetries_discrete", [[1, 0, 0]]))
    with pytest.raises(DatasetLayoutError, match=r"models_info\.json: object 1: .*16 numbers"):
        open_dataset_source(get_protocol("linemod"), root, settings=KW)


def test_a_short_ascii_ply_row_names_the_file_and_row(tmp_path):
    root = write_bop_folder(tmp_path / "lm", FRAMES)
    ply = root / "models_eval" / "obj_000001.ply"
    rows = ["25 25 25", "-25 25 25", "25 -25", "-25 -25 25"]
    ply.write_text(
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n" + "\n".join(rows) + "\n"
    )
    with pytest.raises(ValueError, match=r"obj_000001\.ply: element 'vertex' row 2: 2 values"):
        open_dataset_source(get_protocol("linemod"), root, settings=KW)


def test_visib_fract_outside_0_1_is_a_counted_skip_naming_the_field(tmp_path):
    root = write_bop_folder(tmp_path / "lm", FRAMES)
    infos = root / "test" / "000001" / "scene_gt_info.json"
    _edit(infos, lambda d: d["5"][0].__setitem__("visib_fract", 1.7))
    source, _ = open_dataset_source(get_protocol("linemod"), root, settings=KW)
    assert source.skips.as_dict() == {"annotation_invalid": 1}
    (failed,) = source.failed_targets
    assert (failed.meta.im_id, failed.meta.obj_id) == (5, 2)
    assert f"{infos} image 5 annotation 0: visib_fract: expected in [0, 1], got 1.7" in (
        failed.detail
    )


@pytest.mark.parametrize("obj_id", ["2", 2.0, True])
def test_a_non_integer_obj_id_is_a_counted_skip(tmp_path, obj_id):
    root = write_bop_folder(tmp_path / "lm", FRAMES)
    gt = root / "test" / "000001" / "scene_gt.json"
    _edit(gt, lambda d: d["5"][0].__setitem__("obj_id", obj_id))
    source, _ = open_dataset_source(get_protocol("linemod"), root, settings=KW)
    assert source.skips.as_dict() == {"annotation_invalid": 1}
    assert (1, 5, 2) not in {
        (1, source.meta(i).im_id, source.meta(i).obj_id) for i in range(len(source))
    }
    # No failure row under a guessed id (True and 2.0 once became objects 1 and 2).
    assert source.failed_targets == []


def test_a_gt_pose_behind_the_camera_is_a_counted_failure_row(tmp_path):
    """The cube (half side 25 mm) 10 mm in front of the camera has corners at z = -15 mm."""
    root = write_bop_folder(tmp_path / "lm", FRAMES)
    gt = root / "test" / "000001" / "scene_gt.json"
    _edit(gt, lambda d: d["3"][0].__setitem__("cam_t_m2c", [0.0, 0.0, 10.0]))
    summary, saved = evaluate_folder("linemod", root, tmp_path / "out")
    assert summary["num_pairs"] == 5 and summary["num_scored"] == 4
    assert summary["failed_by_reason"] == {"index: annotation_invalid": 1}
    assert saved["summary"]["index_skips"] == {"annotation_invalid": 1}
    (detail,) = _failures(saved).values()
    assert f"{gt} image 3 annotation 0: cam_R_m2c, cam_t_m2c: puts model points at or behind " in (
        detail
    )
    assert "obj_000001.ply" in detail


@pytest.mark.parametrize(
    ("vertices", "expected"),
    [
        ([[25.0, 25, 25], [np.nan, 0, 0]], "expected finite model points"),
        (np.zeros((0, 3)), r"expected model points of shape \(N, 3\), N >= 1, got \(0, 3\)"),
        ([[25.0, 25, 25]], r"the 1 model point\(s\) lie at one point"),
    ],
)
def test_unusable_model_points_stop_at_open_naming_the_ply(tmp_path, vertices, expected):
    root = write_bop_folder(tmp_path / "lm", FRAMES)
    ply = root / "models_eval" / "obj_000002.ply"
    write_ply(ply, np.asarray(vertices, np.float64))
    options = DatasetOptions(accept_unit_mismatch=True)  # not a unit question: still refused
    with pytest.raises(DatasetLayoutError, match=expected) as err:
        open_dataset_source(get_protocol("linemod"), root, settings=KW, options=options)
    assert str(ply) in str(err.value)
