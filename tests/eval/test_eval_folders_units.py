"""Unit plausibility checks at open time (issue 25 point 5), on BOP and NOCS folders written by
hand (write_bop_folder, eval_helpers.real275_folder), each with one unit slip.

Protects: `cam_t_m2c` in metres, a depth_scale off by 10, a model in metres against a diameter
in mm (BOP and Real275), a diameter in metres, and an 8-bit depth PNG are each an error naming
the file and the likely slip; `--accept-unit-mismatch` opens the folder with a warning; the
consistent folders pass (every other test opens them). Every depth PNG read is checked (an
8-bit one past the probed query is a counted skip naming it); a scene whose first query cannot
be read or has an empty mask is probed on the next one; Real275's GT depth is checked against
its depth map and its 8-bit depth is refused. The eval.py flags map onto `DatasetOptions`.
"""

from __future__ import annotations

import json
import logging
import pickle

import cv2
import numpy as np
import pytest
from helpers.bop_folders import DIAMETER_MM, HALF_MM, KW, REF_BOX, REF_T, instance, write_bop_folder
from helpers.eval_helpers import real275_folder

from o2a_jax.cli.evaluate import dataset_options, parse_args
from o2a_jax.data.readers.ply import write_ply
from o2a_jax.data.readers.validate import UnitMismatch
from o2a_jax.data.skips import DEPTH_NOT_16_BIT, SampleSkipped
from o2a_jax.eval.protocols import get_protocol
from o2a_jax.eval.sources import DatasetOptions, open_dataset_source

FRAMES = {
    (1, 0): [instance(1, REF_BOX, REF_T)],
    (1, 2): [instance(1, REF_BOX, REF_T)],
}
ACCEPT = DatasetOptions(accept_unit_mismatch=True)


def _open(root, options=None, dataset="linemod"):
    options = options or DatasetOptions()
    return open_dataset_source(get_protocol(dataset), root, settings=KW, options=options)


def _edit(path, change):
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def _refused_then_accepted(root, match, caplog, dataset="linemod"):
    with pytest.raises(UnitMismatch, match=match):
        _open(root, dataset=dataset)
    with caplog.at_level(logging.WARNING):
        source, _ = _open(root, ACCEPT, dataset=dataset)
    assert "accepted unit mismatch" in caplog.text
    return source


def test_translation_in_metres_is_named_against_the_depth_map(tmp_path, caplog):
    root = write_bop_folder(tmp_path / "lm", FRAMES)
    gt = root / "test" / "000001" / "scene_gt.json"

    def to_metres(d):
        for frame in d.values():
            for a in frame:
                a["cam_t_m2c"] = [v / 1000 for v in a["cam_t_m2c"]]

    _edit(gt, to_metres)
    source = _refused_then_accepted(
        root, r"scene_gt\.json image 0 annotation 0 \(cam_t_m2c\).*depth/000000\.png.*"
        r"GT translation depth 0\.0008 m .*median depth 0\.8 m.*metres where mm are expected",
        caplog,
    )  # fmt: skip
    # Accepted as it is, the cube 0.8 mm in front of the camera is partly behind it: both
    # instances are failure rows naming the fields, never a refusal after the predictions.
    assert len(source) == 0 and len(source.failed_targets) == 2
    assert all("at or behind the camera" in f.detail for f in source.failed_targets)


def test_depth_scale_off_by_ten_is_named(tmp_path, caplog):
    """YCB-V stores depth at 0.1 mm: a PNG written at 0.1 with depth_scale 1.0 reads 10x too
    shallow."""
    root = write_bop_folder(tmp_path / "ycbv", FRAMES, depth_scale=0.1)
    cams = root / "test" / "000001" / "scene_camera.json"
    _edit(cams, lambda d: [v.__setitem__("depth_scale", 1.0) for v in d.values()])
    _refused_then_accepted(root, r"depth_scale 1\).*median depth 8 m.*factor of 10", caplog)


def test_a_model_in_metres_against_a_diameter_in_mm_is_named(tmp_path, caplog):
    root = write_bop_folder(tmp_path / "lm", FRAMES)
    cube = HALF_MM / 1000 * np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
    write_ply(root / "models_eval" / "obj_000001.ply", cube)
    _refused_then_accepted(
        root, r"obj_000001\.ply \(object 1\): model extent 0\.05\.\.0\.0866 mm .* diameter "
        r"80 mm.*metres read as mm",
        caplog,
    )  # fmt: skip


def test_a_diameter_in_metres_is_named(tmp_path, caplog):
    root = write_bop_folder(tmp_path / "lm", FRAMES)
    info = root / "models_eval" / "models_info.json"
    _edit(info, lambda d: d["1"].__setitem__("diameter", DIAMETER_MM / 1000))
    _refused_then_accepted(root, r"diameter 0\.08 mm.*diameter is in metres", caplog)


def test_an_8_bit_depth_png_is_named(tmp_path, caplog):
    root = write_bop_folder(tmp_path / "lm", FRAMES)
    path = root / "test" / "000001" / "depth" / "000000.png"
    cv2.imwrite(str(path), np.full((48, 64), 200, np.uint8))
    assert cv2.imread(str(path), cv2.IMREAD_UNCHANGED).dtype == np.uint8
    with pytest.raises(UnitMismatch, match=r"depth/000000\.png: depth PNG of dtype uint8, "):
        _open(root)


def test_real275_vertices_in_mm_against_the_diameter_are_named(tmp_path, caplog):
    root = real275_folder(tmp_path)
    models = root / "obj_models" / "real_test"
    _open(root, dataset="real275")  # consistent: opens
    np.savetxt(models / "mug_b_vertices.txt", [[50.0, 0, 0], [-50.0, 0, 0], [0, 20.0, 0]])
    _refused_then_accepted(
        root, r"mug_b_vertices\.txt \(models_info\.json 'mug_b'\): model extent 1e\+05", caplog,
        dataset="real275",
    )  # fmt: skip


def test_the_dataset_flags_map_onto_dataset_options():
    args = parse_args(
        ["--dataset", "tyol", "--targets", "t.json", "--pair-list", "p.txt",
         "--allow-missing-models-info", "--accept-unit-mismatch"]
    )  # fmt: skip
    assert dataset_options(args) == DatasetOptions(
        targets_file="t.json",
        pair_list="p.txt",
        allow_missing_models_info=True,
        accept_unit_mismatch=True,
    )
    assert dataset_options(parse_args(["--all-targets"])) == DatasetOptions(all_targets=True)


def _index_of_image(source, im_id):
    return next(i for i in range(len(source)) if source.meta(i).im_id == im_id)


def test_an_8_bit_depth_png_past_the_probed_query_is_a_counted_skip(tmp_path):
    """depth_scale and the PNG are per image: image 2's 8-bit depth is found when it is read,
    though the units probe (image 0) passed."""
    root = write_bop_folder(tmp_path / "lm", FRAMES)
    path = root / "test" / "000001" / "depth" / "000002.png"
    cv2.imwrite(str(path), np.full((48, 64), 200, np.uint8))
    source, _ = _open(root)
    with pytest.raises(SampleSkipped) as err:
        source[_index_of_image(source, 2)]
    assert err.value.reason == DEPTH_NOT_16_BIT
    assert f"{path}: depth PNG of dtype uint8" in err.value.detail
    accepted, _ = _open(root, ACCEPT)
    pair = accepted[_index_of_image(accepted, 2)]
    assert pair.query_view.depth.max() == pytest.approx(0.2)  # 200 x depth_scale 1 mm, as stored


@pytest.mark.parametrize("first_unusable", ["rgb missing", "mask empty"])
def test_the_units_probe_moves_to_the_next_query_of_the_scene(tmp_path, first_unusable):
    root = write_bop_folder(tmp_path / "lm", FRAMES)
    scene = root / "test" / "000001"
    if first_unusable == "rgb missing":
        (scene / "rgb" / "000000.png").unlink()
    else:
        cv2.imwrite(str(scene / "mask_visib" / "000000_000000.png"), np.zeros((48, 64), np.uint8))
    _open(root)  # consistent: image 2 is probed and passes
    _edit(scene / "scene_gt.json", lambda d: d["2"][0].__setitem__("cam_t_m2c", [0, 0, 8000.0]))
    with pytest.raises(UnitMismatch, match=r"image 2 annotation 0 \(cam_t_m2c\).*depth 8 m"):
        _open(root)


def test_real275_gt_depth_against_the_depth_map_is_named(tmp_path, caplog):
    root = real275_folder(tmp_path)
    gt = root / "gts" / "real_test" / "results_real_test_scene_2_0005.pkl"
    gts = pickle.loads(gt.read_bytes())
    gts["gt_RTs"][1][:3, 3] *= 1000.0  # the mug's translation in mm where NOCS stores metres
    gt.write_bytes(pickle.dumps(gts))
    _refused_then_accepted(
        root, rf"{gt.name} \(gt_RTs of mug_b\) vs .*0005_depth\.png: GT translation depth 800 m"
        r".*depth looks 1000x too small",
        caplog, dataset="real275",
    )  # fmt: skip


def test_real275_8_bit_depth_is_refused_at_open_and_at_read(tmp_path):
    root = real275_folder(tmp_path)
    path = root / "split" / "real_test" / "scene_2" / "0005_depth.png"
    cv2.imwrite(str(path), np.full((48, 64), 200, np.uint8))
    with pytest.raises(UnitMismatch, match=r"0005_depth\.png: depth PNG of dtype uint8"):
        _open(root, dataset="real275")
    source, _ = _open(root, ACCEPT, dataset="real275")
    reader = source.reader
    reader.accept_unit_mismatch = False
    with pytest.raises(SampleSkipped) as err:
        reader.view(2, 5, "mug_b", 6)
    assert err.value.reason == DEPTH_NOT_16_BIT and str(path) in err.value.detail
