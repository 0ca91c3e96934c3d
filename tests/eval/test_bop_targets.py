"""Every BOP target counts in the eval reports (issue 17 items 1 and 5).

Protects: a `test_targets_bop19.json` at the data root restricts the queries to its targets
(inst_count instances of the object in that image), `--all-targets` evaluates every instance;
a listed target without a pair, an instance whose annotation the reader dropped, and a query
without object pixels are failure rows (an error in every metric, counted by reason in
results.json and report.md), a 20-pixel query is scored, and the recall is over all targets;
a malformed target list is an error naming the file and entry, one that is not UTF-8 an error
naming the file. The BOP folder is the hand-written one of test_readers.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from helpers.dataset_folders import box_mask, write_bop
from helpers.eval_helpers import evaluate_folder

from o2a_jax.data.record_settings import RecordSettings
from o2a_jax.eval import reports
from o2a_jax.eval.protocols import get_protocol
from o2a_jax.eval.sources import (
    MISSING_TARGET,
    DatasetOptions,
    open_dataset_source,
    read_bop_targets,
)

KW = RecordSettings(crop_size=16, max_symmetries=128, roc_rule="clip", min_query_pixels=1)


def _targets(root, entries):
    (root / "test_targets_bop19.json").write_text(json.dumps(entries))


def _queries(source):
    return sorted(
        (
            int(source.reader.pair_instances(i)[1].scene_dir.name),
            source.reader.pair_instances(i)[1].im_id,
            source.reader.pair_instances(i)[1].obj_id,
        )
        for i in source.indices
    )


def test_targets_restrict_the_queries_and_all_targets_lifts_it(tmp_path):
    root = write_bop(tmp_path / "lm")
    protocol = get_protocol("linemod")
    everything, _ = open_dataset_source(protocol, root, settings=KW)
    _targets(root, [
        {"scene_id": 1, "im_id": 3, "obj_id": 1, "inst_count": 1},
        {"scene_id": 2, "im_id": 2, "obj_id": 2, "inst_count": 1},
        {"scene_id": 2, "im_id": 9, "obj_id": 2, "inst_count": 1},  # no such image
    ])  # fmt: skip
    listed, _ = open_dataset_source(protocol, root, settings=KW)
    assert _queries(listed) == [(1, 3, 1), (2, 2, 2)]
    assert listed.skips.as_dict()[MISSING_TARGET] == 1
    lifted, _ = open_dataset_source(
        protocol, root, settings=KW, options=DatasetOptions(all_targets=True)
    )
    assert _queries(lifted) == _queries(everything) and len(everything) > 2


def test_index_skips_and_missing_targets_reach_the_report(tmp_path):
    root = write_bop(tmp_path / "lm")  # scene 2 frame 5 has a broken camera entry
    _targets(root, [
        {"scene_id": 1, "im_id": 0, "obj_id": 1, "inst_count": 1},
        {"scene_id": 2, "im_id": 1, "obj_id": 2, "inst_count": 2},  # one instance only
    ])  # fmt: skip
    summary, saved = evaluate_folder("linemod", root, tmp_path / "out")
    assert summary["num_pairs"] == 3 and summary["num_scored"] == 2  # 3 listed instances
    assert saved["summary"]["failed_by_reason"] == {f"index: {MISSING_TARGET}": 1}
    assert saved["summary"]["index_skips"] == {MISSING_TARGET: 1, "annotation_invalid": 1}
    failed = [p for p in saved["pairs"] if not p["scored"]]
    assert [(p["scene_id"], p["im_id"], p["obj_id"]) for p in failed] == [(2, 1, 2)]
    assert "left out while indexing" in (tmp_path / "out" / reports.REPORT_MD).read_text()


def test_small_and_empty_queries_count_and_recall_is_over_all_targets(tmp_path):
    root = write_bop(tmp_path / "lm")  # scene 2 frame 5 (object 2): broken camera entry
    masks = root / "test" / "000001" / "mask_visib"
    cv2.imwrite(str(masks / "000007_000000.png"), box_mask(6, 8, 10, 13))  # 20 pixels
    cv2.imwrite(str(masks / "000003_000001.png"), box_mask(0, 0, 0, 0))  # no pixel
    summary, saved = evaluate_folder("linemod", root, tmp_path / "out")
    pairs = {(p["scene_id"], p["im_id"], p["obj_id"]): p for p in saved["pairs"]}
    # six annotated instances with a pair + the instance of the broken frame
    assert len(pairs) == summary["num_pairs"] == 7
    small, empty, broken = pairs[(1, 7, 1)], pairs[(1, 3, 1)], pairs[(2, 5, 2)]
    assert (cv2.imread(str(masks / "000007_000000.png"), 0) > 0).sum() == 20
    assert small["scored"] and small["valid"] and small["add_01d_correct"] == 1
    assert not empty["scored"] and empty["failure"] == "query_too_few_pixels"
    assert not broken["scored"] and broken["failure"] == "index: annotation_invalid"
    assert "scene_camera.json" in broken["failure_detail"]
    assert summary["failed_by_reason"] == {
        "index: annotation_invalid": 1,
        "query_too_few_pixels": 1,
    }
    rows = {r["label"]: r for r in saved["summary"]["table"]["rows"]}
    protocol = get_protocol("linemod")
    for obj_id in (1, 2):
        mine = [p for p in pairs.values() if p["obj_id"] == obj_id]
        row = rows[protocol.object_name(obj_id)]
        assert row["count"] == len(mine) == (3 if obj_id == 1 else 4)
        expected = np.mean([p["scored"] and p["add_01d_correct"] for p in mine])
        assert row["values"]["ADD(S)-0.1d"] == pytest.approx(expected)
    # the oracle solves every scored target exactly: recall = scored / all targets
    assert rows[protocol.object_name(1)]["values"]["ADD(S)-0.1d"] == pytest.approx(2 / 3)
    assert rows[protocol.object_name(2)]["values"]["ADD(S)-0.1d"] == pytest.approx(3 / 4)
    report = (tmp_path / "out" / reports.REPORT_MD).read_text()
    assert "targets: 7" in report and "query_too_few_pixels 1" in report


def test_a_malformed_target_list_names_the_file_and_entry(tmp_path):
    path = tmp_path / "test_targets_bop19.json"
    path.write_text(json.dumps([{"scene_id": 1, "im_id": 0, "obj_id": 1}]))
    with pytest.raises(ValueError, match=r"test_targets_bop19\.json: entry 0: .*inst_count"):
        read_bop_targets(path)
    path.write_bytes(b"\xff\xfe[ not utf-8 \x80")
    with pytest.raises(ValueError, match=r"test_targets_bop19\.json: unreadable BOP target list"):
        read_bop_targets(path)
