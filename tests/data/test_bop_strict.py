"""The BOP reader refuses to guess (a BOP-toolkit-layout folder written by hand in
tests/helpers/dataset_folders.py, then damaged here one field at a time).

Protects: a frame without `depth_scale` is a counted skip naming scene_camera.json and the
field (no 1.0 default); an image annotated in scene_gt.json without a camera entry is counted,
not dropped silently; one broken annotation skips only that instance, not its frame (so the
frame's other object keeps its pairs); an annotated object missing from models_info.json (or
without its diameter) is a DatasetLayoutError naming the file and the object.
"""

from __future__ import annotations

import json
import logging

import pytest
from helpers.dataset_folders import write_bop

from o2a_jax.data import skips
from o2a_jax.data.readers import BopReader, DatasetLayoutError
from o2a_jax.data.record_settings import RecordSettings

KW = RecordSettings(crop_size=16, max_symmetries=128, roc_rule="clip", min_query_pixels=10)


def _edit(path, change):
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def _reader(root):
    return BopReader(root, "test", settings=KW)


def _keys(reader):
    return {(i.scene_dir.name, i.im_id, i.obj_id) for i in reader.instances}


def test_missing_depth_scale_skips_that_frame_with_the_file_and_field(tmp_path, caplog):
    root = write_bop(tmp_path / "d", broken_frame=False)
    before = _keys(_reader(root))
    cams = root / "test" / "000001" / "scene_camera.json"
    _edit(cams, lambda d: d["7"].pop("depth_scale"))
    with caplog.at_level(logging.WARNING):
        reader = _reader(root)
    assert _keys(reader) == before - {("000001", 7, 1)}
    assert reader.skips.as_dict() == {skips.ANNOTATION_INVALID: 1}
    assert "scene_camera.json image 7" in caplog.text and "depth_scale" in caplog.text


def test_an_image_without_a_camera_entry_is_counted(tmp_path, caplog):
    root = write_bop(tmp_path / "d", broken_frame=False)
    _edit(root / "test" / "000002" / "scene_camera.json", lambda d: d.pop("2"))
    with caplog.at_level(logging.WARNING):
        reader = _reader(root)
    assert ("000002", 2, 2) not in _keys(reader)
    assert reader.skips.as_dict() == {skips.ANNOTATION_INVALID: 1}
    assert "no entry for image 2" in caplog.text


def test_one_broken_annotation_skips_only_its_instance(tmp_path):
    root = write_bop(tmp_path / "d", broken_frame=False)
    before = _keys(_reader(root))
    _edit(root / "test" / "000001" / "scene_gt.json", lambda d: d["3"][0].update(cam_t_m2c=[1]))
    reader = _reader(root)
    assert _keys(reader) == before - {("000001", 3, 2)}  # obj 1 of frame 3 stays
    assert ("000001", 3, 1) in _keys(reader)
    assert reader.skips.as_dict() == {skips.ANNOTATION_INVALID: 1}


def test_an_object_missing_from_models_info_is_an_error_naming_file_and_object(tmp_path):
    root = write_bop(tmp_path / "d", broken_frame=False)
    info = root / "models_eval" / "models_info.json"
    _edit(info, lambda d: d.pop("2"))
    with pytest.raises(DatasetLayoutError, match=r"models_info\.json: objects \[2\] have no entry"):
        _reader(root)
    write_bop(tmp_path / "e", broken_frame=False)
    info = tmp_path / "e" / "models_eval" / "models_info.json"
    _edit(info, lambda d: d["1"].pop("diameter"))
    with pytest.raises(DatasetLayoutError, match=r"objects \[1\] no 'diameter'"):
        _reader(tmp_path / "e")
