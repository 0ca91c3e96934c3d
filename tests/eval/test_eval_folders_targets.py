"""BOP target lists follow the benchmark's own rules (issue 25 point 1), on BOP folders written
here by hand in the documented layout (docs/evaluation.md §10.1: scene_camera.json,
scene_gt.json, scene_gt_info.json, rgb/, depth/, mask_visib/, models_eval/).

Protects: a pair-list protocol (TYO-L) scores its listed pairs even with a
`test_targets_bop19.json` at the root, and `--targets FILE` opts it in; `inst_count` picks the
instances with visib_fract >= 0.1, best visible first, never the first in scene_gt order (ties
in scene_gt order); a dropped instance takes a missing slot only when it would have been chosen
(visib_fract >= 0.1, best first), so the failure row names the right annotation and reason;
negative, zero, fractional, string or boolean counts and duplicate keys are errors naming file
and entry; a target list without visib_fract where a choice is needed names scene_gt_info.json;
LM-O targets of a non-LM-O object are counted apart and leave the LM-O table as it is;
`--targets` and `--pair-list` resolve by one rule (absolute, else the working directory, else
the data root; else an error naming both) and are refused where they would do nothing, as is
`--all-targets` on TYO-L.
"""

from __future__ import annotations

import json

import pytest
from helpers.bop_folders import (
    CROWDED,
    KW,
    REF_BOX,
    REF_T,
    instance,
    write_bop_folder,
    write_targets,
)
from helpers.eval_helpers import evaluate_folder

from o2a_jax.data.readers import DatasetLayoutError
from o2a_jax.eval import reports
from o2a_jax.eval.protocols import get_protocol
from o2a_jax.eval.sources import (
    MISSING_TARGET,
    OUTSIDE_PROTOCOL,
    DatasetOptions,
    open_dataset_source,
    read_bop_targets,
)


def queries(source) -> list[tuple[int, int, int, int]]:
    """(scene, image, object, k) of the query of every evaluated pair, in order."""
    out = []
    for i in source.indices:
        q = source.reader.pair_instances(i)[1]
        out.append((int(q.scene_dir.name), q.im_id, q.obj_id, q.k))
    return out


def test_pair_list_protocol_ignores_the_root_targets_unless_given_with_targets(tmp_path):
    """TYO-L: the Oryon pair list is the benchmark; BOP's root target list (listing one other
    image) neither drops a listed pair nor adds failure rows; `--targets FILE` intersects."""
    frames = {**CROWDED, (1, 8): [instance(2, (10, 10, 40, 52), (0, 0, 780))]}
    root = write_bop_folder(tmp_path / "tyol", frames)
    (root / "fixed_split" / "test").mkdir(parents=True)
    (root / "fixed_split" / "test" / "instance_list.txt").write_text(
        "test, 1 0, 1 4, 1\ntest, 1 6, 1 8, 2\n"
    )
    targets = write_targets(root / "test_targets_bop19.json", [(1, 0, 1, 1), (1, 8, 2, 1)])
    protocol = get_protocol("tyol")
    assert not protocol.bop_targets and get_protocol("lmo").bop_targets
    listed, _ = open_dataset_source(protocol, root, settings=KW)
    assert queries(listed) == [(1, 4, 1, 0), (1, 8, 2, 0)]  # both listed pairs, as listed
    assert listed.failed_targets == [] and MISSING_TARGET not in listed.skips.as_dict()
    opted, _ = open_dataset_source(
        protocol, root, settings=KW, options=DatasetOptions(targets_file=str(targets))
    )
    assert queries(opted) == [(1, 8, 2, 0)]  # (1, 0, 1): listed target, no listed pair
    assert [(f.meta.scene_id, f.meta.im_id, f.meta.obj_id) for f in opted.failed_targets] == [
        (1, 0, 1)
    ]
    with pytest.raises(ValueError, match="--targets and --all-targets"):
        open_dataset_source(
            protocol, root, settings=KW,
            options=DatasetOptions(targets_file=str(targets), all_targets=True),
        )  # fmt: skip
    (root / "fixed_split" / "other").mkdir()
    (root / "fixed_split" / "other" / "instance_list.txt").write_text("test, 1 6, 1 8, 2\n")
    with pytest.raises(ValueError, match=r"several pair lists .*--pair-list"):
        open_dataset_source(protocol, root, settings=KW)
    chosen, _ = open_dataset_source(
        protocol, root, settings=KW,
        options=DatasetOptions(pair_list="fixed_split/other/instance_list.txt"),
    )  # fmt: skip
    assert queries(chosen) == [(1, 8, 2, 0)]


@pytest.mark.parametrize(
    ("count", "chosen", "missing"),
    [(1, [1], 0), (2, [1, 2], 0), (3, [1, 2], 1)],
)
def test_inst_count_chooses_the_visible_instances_best_first(tmp_path, count, chosen, missing):
    """BOP counts instances with visib_fract >= 0.1 (bop_toolkit visib_gt_min): the 0.4 %
    visible first annotation is never a target; a third listed instance is a failure row."""
    root = write_bop_folder(tmp_path / "lm", CROWDED)
    write_targets(root / "test_targets_bop19.json", [(1, 4, 1, count)])
    source, _ = open_dataset_source(get_protocol("linemod"), root, settings=KW)
    assert queries(source) == [(1, 4, 1, k) for k in sorted(chosen)]
    failed = source.failed_targets
    assert len(failed) == missing
    assert all(f.reason == "index: " + MISSING_TARGET for f in failed)
    assert source.skips.as_dict().get(MISSING_TARGET, 0) == missing


def test_targets_need_visib_fract_to_choose(tmp_path):
    root = write_bop_folder(tmp_path / "lm", CROWDED, info=False)
    write_targets(root / "test_targets_bop19.json", [(1, 4, 1, 1)])
    with pytest.raises(DatasetLayoutError, match=r"scene_gt_info\.json: image 4 annotation 0: "
                       r"no visib_fract"):  # fmt: skip
        open_dataset_source(get_protocol("linemod"), root, settings=KW)
    source, _ = open_dataset_source(
        get_protocol("linemod"), root, settings=KW, options=DatasetOptions(all_targets=True)
    )
    assert len(source) == 5  # every annotated instance; no choice needed


@pytest.mark.parametrize(
    ("entries", "where"),
    [
        ([(1, 4, 1, -1)], r"entry 0: .*inst_count: expected an integer >= 1, got -1"),
        ([(1, 4, 1, 0)], r"entry 0: .*inst_count: expected an integer >= 1, got 0"),
        ([(1, 4, 1, 1.5)], r"entry 0: .*inst_count: .*got 1\.5"),
        ([(1, 4, 1, "2")], r"entry 0: .*inst_count: .*got '2'"),
        ([(1, 0, 1, 1), (1, 4, 1, True)], r"entry 1: .*inst_count: .*got True"),
        ([(1.0, 4, 1, 1)], r"entry 0: .*scene_id: .*got 1\.0"),
        ([(1, 4, 1, 1), (1, 0, 1, 1), (1, 4, 1, 2)], r"entry 2: duplicate target .*entry 0"),
    ],
)
def test_invalid_counts_and_duplicate_keys_name_file_and_entry(tmp_path, entries, where):
    path = write_targets(tmp_path / "test_targets_bop19.json", entries)
    with pytest.raises(ValueError, match=r"test_targets_bop19\.json: " + where):
        read_bop_targets(path)


def test_lmo_targets_of_other_objects_are_counted_apart_not_table_rows(tmp_path):
    """Object 2 (benchvise) is no LM-O object: its listed targets are an index skip, the LM-O
    table holds object 1 (ape) alone with its recall over its own targets."""
    root = write_bop_folder(tmp_path / "lmo", CROWDED)
    write_targets(
        root / "test_targets_bop19.json", [(1, 0, 1, 1), (1, 4, 1, 2), (1, 6, 2, 1), (1, 9, 2, 3)]
    )
    summary, saved = evaluate_folder("lmo", root, tmp_path / "out")
    assert summary["num_pairs"] == 3 and summary["num_failed"] == 0
    assert {p["obj_id"] for p in saved["pairs"]} == {1}
    assert saved["summary"]["index_skips"] == {OUTSIDE_PROTOCOL: 4}
    rows = {r["label"]: r for r in saved["summary"]["table"]["rows"]}
    ape = get_protocol("lmo").object_name(1)
    assert rows[ape]["count"] == 3 and rows[ape]["values"]["ADD(S)-0.1d"] == pytest.approx(1.0)
    assert get_protocol("lmo").object_name(2) not in rows
    assert f"{OUTSIDE_PROTOCOL} 4" in (tmp_path / "out" / reports.REPORT_MD).read_text()


def test_visib_fract_ties_keep_scene_gt_order(tmp_path):
    frames = {
        (1, 0): [instance(1, REF_BOX, REF_T)],
        (1, 4): [
            instance(1, REF_BOX, REF_T, visib=0.3),
            instance(1, REF_BOX, REF_T, visib=0.6),
            instance(1, REF_BOX, REF_T, visib=0.6),
        ],
    }
    root = write_bop_folder(tmp_path / "lm", frames)
    targets = root / "test_targets_bop19.json"
    for count, chosen in ((1, [1]), (2, [1, 2]), (3, [0, 1, 2])):
        write_targets(targets, [(1, 4, 1, count)])
        source, _ = open_dataset_source(get_protocol("linemod"), root, settings=KW)
        assert queries(source) == [(1, 4, 1, k) for k in chosen]


def test_a_dropped_instance_fills_a_slot_only_where_it_would_have_been_chosen(tmp_path):
    """Image 4: annotation 0 (visib 0.004, never a target) and annotation 1 (visib 0.8) are
    broken, annotation 2 (visib 0.5) is usable. Two listed instances: annotation 2 and the
    failure row of annotation 1; three: a third slot without any instance (MISSING_TARGET),
    never annotation 0's drop."""
    root = write_bop_folder(tmp_path / "lm", CROWDED)
    gt = root / "test" / "000001" / "scene_gt.json"
    data = json.loads(gt.read_text())
    for k in (0, 1):
        data["4"][k]["cam_R_m2c"] = [1.0, 0, 0, 0, 1, 0, 0, 0, -1]  # a reflection
    gt.write_text(json.dumps(data))
    targets = root / "test_targets_bop19.json"
    broken = "index: annotation_invalid"
    for count, reasons in ((2, [broken]), (3, [broken, "index: " + MISSING_TARGET])):
        write_targets(targets, [(1, 4, 1, count)])
        source, _ = open_dataset_source(get_protocol("linemod"), root, settings=KW)
        assert queries(source) == [(1, 4, 1, 2)]
        assert [f.reason for f in source.failed_targets] == reasons
        assert f"{gt} image 4 annotation 1: cam_R_m2c" in source.failed_targets[0].detail


def test_path_flags_follow_one_rule_and_idle_flags_are_refused(tmp_path, monkeypatch):
    frames = {**CROWDED, (1, 8): [instance(2, (10, 10, 40, 52), (0, 0, 780))]}
    root = write_bop_folder(tmp_path / "tyol", frames)
    (root / "fixed_split" / "test").mkdir(parents=True)
    (root / "fixed_split" / "test" / "instance_list.txt").write_text(
        "test, 1 0, 1 4, 1\ntest, 1 6, 1 8, 2\n"
    )
    write_targets(root / "picked.json", [(1, 8, 2, 1)])
    monkeypatch.chdir(tmp_path)
    protocol = get_protocol("tyol")
    by_root, _ = open_dataset_source(  # relative to the data root (not in the working dir)
        protocol, root, settings=KW, options=DatasetOptions(targets_file="picked.json")
    )
    by_cwd, _ = open_dataset_source(  # relative to the working directory
        protocol, root, settings=KW, options=DatasetOptions(targets_file="tyol/picked.json")
    )
    assert queries(by_root) == queries(by_cwd) == [(1, 8, 2, 0)]
    with pytest.raises(FileNotFoundError) as err:
        open_dataset_source(
            protocol, root, settings=KW, options=DatasetOptions(targets_file="nowhere.json")
        )
    assert f"--targets: nowhere.json is not a file (tried {tmp_path / 'nowhere.json'} and " \
        f"{root / 'nowhere.json'})" in str(err.value)  # fmt: skip
    with pytest.raises(ValueError, match=r"--all-targets: tyol follows its pair list"):
        open_dataset_source(protocol, root, settings=KW, options=DatasetOptions(all_targets=True))
    listing = str(root / "fixed_split" / "test" / "instance_list.txt")
    with pytest.raises(ValueError, match=r"--pair-list: linemod pairs by its 'first_view' rule"):
        open_dataset_source(
            get_protocol("linemod"), root, settings=KW, options=DatasetOptions(pair_list=listing)
        )
