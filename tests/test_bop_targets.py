"""BOP target lists and index skips in the eval reports (issue 17 items 1 and 5).

Protects: a `test_targets_bop19.json` at the data root restricts the queries to its targets
(inst_count instances of the object in that image), `--all-targets` evaluates every instance,
a listed target without a pair and the frames the reader skipped while indexing are counted in
results.json's `skipped_by_reason` (prefixed "index: "), and a malformed target list is an
error naming the file and entry. The BOP folder is the hand-written one of test_readers.
"""

from __future__ import annotations

import json

import pytest
from test_readers import _write_bop

from o2a_jax.eval import reports
from o2a_jax.eval.pipeline import EvalRequest, evaluate
from o2a_jax.eval.predictors import oracle_predictor
from o2a_jax.eval.protocols import get_protocol
from o2a_jax.eval.sources import MISSING_TARGET, open_dataset_source, read_bop_targets

KW = {"crop_size": 16, "max_symmetries": 128, "roc_rule": "clip", "min_query_pixels": 1}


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
    root = _write_bop(tmp_path / "lm")
    protocol = get_protocol("linemod")
    everything, _ = open_dataset_source(protocol, root, record_kwargs=KW)
    _targets(root, [
        {"scene_id": 1, "im_id": 3, "obj_id": 1, "inst_count": 1},
        {"scene_id": 2, "im_id": 2, "obj_id": 2, "inst_count": 1},
        {"scene_id": 2, "im_id": 9, "obj_id": 2, "inst_count": 1},  # no such image
    ])  # fmt: skip
    listed, _ = open_dataset_source(protocol, root, record_kwargs=KW)
    assert _queries(listed) == [(1, 3, 1), (2, 2, 2)]
    assert listed.skips.as_dict()[MISSING_TARGET] == 1
    lifted, _ = open_dataset_source(protocol, root, record_kwargs=KW, all_targets=True)
    assert _queries(lifted) == _queries(everything) and len(everything) > 2


def test_index_skips_and_missing_targets_reach_the_report(tmp_path):
    root = _write_bop(tmp_path / "lm")  # scene 2 frame 5 has a broken camera entry
    _targets(root, [
        {"scene_id": 1, "im_id": 0, "obj_id": 1, "inst_count": 1},
        {"scene_id": 2, "im_id": 1, "obj_id": 2, "inst_count": 2},  # one instance only
    ])  # fmt: skip
    request = EvalRequest(
        dataset="linemod", data_root=str(root), workdir=str(tmp_path / "out"),
        batch_size=2, progress=False, num_overlays=0,
    )  # fmt: skip
    summary = evaluate(request, predictor=oracle_predictor)
    saved = json.loads((tmp_path / "out" / reports.RESULTS_JSON).read_text())["summary"]
    assert summary["num_pairs"] == 2
    assert saved["skipped_by_reason"] == {
        f"index: {MISSING_TARGET}": 1,
        "index: annotation_invalid": 1,
    }
    assert saved["num_skipped"] == 2


def test_a_malformed_target_list_names_the_file_and_entry(tmp_path):
    path = tmp_path / "test_targets_bop19.json"
    path.write_text(json.dumps([{"scene_id": 1, "im_id": 0, "obj_id": 1}]))
    with pytest.raises(ValueError, match=r"test_targets_bop19\.json: entry 0: .*inst_count"):
        read_bop_targets(path)
