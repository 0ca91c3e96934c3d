"""Evaluation: the full path with a ROC oracle, eval.py on a tiny checkpoint (numbers recomputed
from the per-pair JSON), invalid queries, VSD, the BOP CSV, and bad input."""

from __future__ import annotations

import csv
import dataclasses
import importlib.util
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest
from helpers.eval_helpers import small_experiment, write_config_json, write_random_checkpoint
from helpers.metric_refs import add_ref, adds_ref, rotation_deg_ref, vocap_ref
from helpers.reference_paths import REPO

from o2a_jax.checkpoint import Checkpointer
from o2a_jax.config import to_dict
from o2a_jax.data.skips import SampleSkipped
from o2a_jax.data.synthetic.bop_export import write_bop_dataset
from o2a_jax.data.synthetic.generator import SyntheticPairSource
from o2a_jax.eval import metric_registry, reports, scoring
from o2a_jax.eval.pipeline import EvalRequest, evaluate
from o2a_jax.eval.progress import ProgressBar
from o2a_jax.eval.protocols import get_protocol, known_protocols
from o2a_jax.eval.runner import EvalPair
from o2a_jax.eval.synthetic_source import MODEL_POINTS, open_synthetic_source
from o2a_jax.eval.vsd import vsd_from_depths
from o2a_jax.inference.loading import load_model
from o2a_jax.inference.predictors import oracle_predictor
from o2a_jax.inference.solver import SolverSettings
from o2a_jax.models.config import tiny
from o2a_jax.models.structure import host_init

SYNTHETIC_BOP_CSV = "o2a_synthetic-heldout.csv"  # METHOD_DATASET-SPLIT.csv of the default run
EXPECTED_FILES = (
    [reports.RESULTS_JSON, reports.REPORT_MD, SYNTHETIC_BOP_CSV]
    + list(reports.CURVE_FILES)
    + list(reports.HIST_FILES)
)


def _eval_module():
    spec = importlib.util.spec_from_file_location("o2a_eval_cli", REPO / "eval.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _request(tmp_path: Path, name: str, **kw) -> EvalRequest:
    return EvalRequest(
        dataset="synthetic",
        workdir=str(tmp_path / name),
        batch_size=1,
        progress=False,
        num_overlays=2,
        **kw,
    )


class Unsolvable:
    """A source whose pair `bad` keeps only 3 query mask pixels (too few for the solver)."""

    def __init__(self, source, bad: int) -> None:
        self.source, self.bad = source, bad

    def __len__(self) -> int:
        return len(self.source)

    def meta(self, index: int):
        return self.source.meta(index)

    def __getitem__(self, index: int) -> EvalPair:
        pair = self.source[index]
        if index != self.bad:
            return pair
        record = dict(pair.record)
        mask = record["query_mask"].copy()
        keep = np.flatnonzero(mask.reshape(-1))[:3]
        mask[:] = False
        mask.reshape(-1)[keep] = True
        record["query_mask"] = mask
        return EvalPair(pair.meta, record, pair.query_view)


class SkipOne(Unsolvable):
    def __getitem__(self, index: int) -> EvalPair:
        if index == self.bad:
            raise SampleSkipped("query_too_few_pixels", "injected")
        return self.source[index]


def test_oracle_roc_gives_exact_poses_through_crop_solver_metrics_and_reports(tmp_path):
    # Views at most 10 deg apart with little roll: the test-time ROC rule clips query points
    # outside the reference's box, which makes even the oracle inexact on wide view changes
    # (seen: 0.8 deg on one pair of the default 20-150 deg views).
    cfg = small_experiment(num_heldout_pairs=6)
    close_views = dataclasses.replace(
        cfg.data.synthetic, view_angle_min_deg=0.0, view_angle_max_deg=10.0, inplane_max_deg=10.0
    )
    summary = evaluate(
        _request(tmp_path, "oracle"),
        predictor=oracle_predictor,
        synthetic_data=dataclasses.replace(cfg.data, synthetic=close_views),
    )
    out = tmp_path / "oracle"
    for name in EXPECTED_FILES:
        assert (out / name).is_file(), name
    assert len(list((out / reports.OVERLAY_DIR).glob("*.png"))) == 2
    data = json.loads((out / reports.RESULTS_JSON).read_text())
    pairs = data["pairs"]
    assert summary["num_pairs"] == len(pairs) == 6 and summary["num_invalid"] == 0
    mean = next(r for r in data["summary"]["table"]["summary"] if r["label"] == "mean")
    assert mean["values"]["ADD(S)-0.1d"] == 1.0
    for p in pairs:
        assert p["valid"]
        assert rotation_deg_ref(p["pred_pose"], p["gt_pose"]) < 0.5
        t_err = np.linalg.norm(np.subtract(p["pred_pose"], p["gt_pose"])[:3, 3])
        assert t_err < 2e-3
        assert p["adds_01d_m"] < 0.02 * p["diameter_m"]
    assert "Metric mode: `default`" in (out / reports.REPORT_MD).read_text()


def test_unsolvable_and_unbuildable_queries_are_failures_in_every_metric(tmp_path, monkeypatch):
    cfg = small_experiment(num_heldout_pairs=6)
    protocol = get_protocol("synthetic")
    source, models = open_synthetic_source(protocol, cfg.data)
    defective = SkipOne(Unsolvable(source, bad=1), bad=4)
    scored_indices = []  # the pairs any metric was computed for
    add_spec = metric_registry.METRICS["auc_add"]

    def recording_add(pairs):
        scored_indices.extend(o.index for o in pairs.outcomes)
        return add_spec.per_pair(pairs)

    monkeypatch.setitem(
        metric_registry.METRICS, "auc_add", dataclasses.replace(add_spec, per_pair=recording_add)
    )
    summary = evaluate(
        _request(tmp_path, "invalid"), predictor=oracle_predictor, source=(defective, models)
    )
    # under the "failure" policy the unsolvable query (1) gets no metric computed at all
    assert sorted(scored_indices) == [0, 2, 3, 5]
    monkeypatch.setitem(metric_registry.METRICS, "auc_add", add_spec)
    data = json.loads((tmp_path / "invalid" / reports.RESULTS_JSON).read_text())
    pairs = data["pairs"]
    # every target stays: 4 scored, the unsolvable one and the unbuildable one failed
    assert [p["index"] for p in pairs] == list(range(6))
    assert summary["num_pairs"] == 6 and summary["num_scored"] == 4
    assert summary["failed_by_reason"] == {"query_too_few_pixels": 1, "solver_failed": 1}
    assert summary["num_failed"] == 2 and summary["num_invalid"] == 1
    assert summary["unscorable"] == "failure"
    bad = next(p for p in pairs if p["index"] == 1)
    assert not bad["scored"] and not bad["valid"] and bad["num_points"] == 3
    assert np.allclose(bad["pred_rel_pose"], np.eye(4))  # the fallback pose, kept for reference
    skipped = next(p for p in pairs if p["index"] == 4)
    assert skipped["failure"] == "query_too_few_pixels" and skipped["pred_pose"] is None
    assert skipped["obj_id"] == source.meta(4).obj_id
    for p in (bad, skipped):  # an error in every metric; null (not Infinity) in the JSON
        assert p["add_01d_correct"] == 0 and p["add_m"] is None and p["adds_m"] is None
        assert all(p[k] == 0 for k in p if re.fullmatch(r"\d+deg\d+cm", k))
    assert all(p["scored"] and p["add_01d_correct"] == 1 for p in pairs if p["index"] not in (1, 4))
    table = data["summary"]["table"]
    for row in table["rows"]:  # per object: recall over all its targets, failures included
        mine = [p for p in pairs if reports_label(protocol, p["obj_id"]) == row["label"]]
        assert row["count"] == len(mine)
        assert row["values"]["ADD(S)-0.1d"] == pytest.approx(
            np.mean([p["add_01d_correct"] for p in mine])
        )
        adds = [np.inf if p["adds_m"] is None else p["adds_m"] for p in mine]
        assert row["values"]["ADD-S AUC"] == pytest.approx(vocap_ref(adds), abs=1e-12)
    csv_rows = list(
        csv.DictReader(io.StringIO((tmp_path / "invalid" / SYNTHETIC_BOP_CSV).read_text()))
    )
    assert len(csv_rows) == 4  # a failed target has no estimate in the BOP results
    report = (tmp_path / "invalid" / reports.REPORT_MD).read_text()
    assert "failed 2" in report and "solver_failed 1" in report
    assert "query_too_few_pixels 1" in report

    # the official handling: the unsolvable query is scored with T_ref, as the official code does
    summary = evaluate(
        _request(tmp_path, "official", unscorable="official"),
        predictor=oracle_predictor,
        source=(defective, models),
    )
    pairs = json.loads((tmp_path / "official" / reports.RESULTS_JSON).read_text())["pairs"]
    assert summary["num_scored"] == 5 and summary["failed_by_reason"] == {"query_too_few_pixels": 1}
    assert summary["num_invalid"] == 1
    bad = next(p for p in pairs if p["index"] == 1)
    assert bad["scored"] and not bad["valid"] and np.allclose(bad["pred_rel_pose"], np.eye(4))
    assert bad["add_m"] == pytest.approx(
        add_ref(bad["pred_pose"], bad["gt_pose"], _points(models, bad))
    )


def reports_label(protocol, obj_id: int) -> str:
    return protocol.object_name(obj_id)


def _points(models, pair) -> np.ndarray:
    return models[pair["obj_id"]].points


def test_eval_cli_on_tiny_checkpoint_writes_every_file_and_its_numbers_recompute(tmp_path):
    # A converted checkpoint of random tiny-model weights (no training in the test: a train.py
    # step compiles for minutes on a contended 2-core CPU); eval.py loads it like any other.
    cfg = small_experiment(num_heldout_pairs=8)
    ckpt = write_random_checkpoint(tmp_path / "ckpt", cfg.model)
    config = write_config_json(tmp_path / "config.json", cfg)
    out = tmp_path / "run"
    code = _eval_module().main(
        [
            "--config",
            str(config),
            "--checkpoint",
            str(ckpt),
            "--workdir",
            str(out),
            "--max-pairs",
            "5",
            "--batch-size",
            "1",
        ]
    )
    assert code == 0
    for name in EXPECTED_FILES:
        assert (out / name).is_file(), name
    data = json.loads((out / reports.RESULTS_JSON).read_text())
    pairs, summary = data["pairs"], data["summary"]
    assert len(pairs) == 5 and summary["metrics_mode"] == "default"

    generator = SyntheticPairSource(cfg.data.synthetic, "heldout")
    by_obj: dict[int, list] = {}
    for p in pairs:
        points = generator.model_points(p["obj_id"], MODEL_POINTS).astype(np.float64)
        assert p["add_m"] == pytest.approx(
            add_ref(p["pred_pose"], p["gt_pose"], points), rel=1e-4, abs=1e-7
        )
        assert p["adds_m"] == pytest.approx(
            adds_ref(p["pred_pose"], p["gt_pose"], points), rel=1e-4, abs=1e-7
        )
        assert p["rot_deg"] == pytest.approx(
            rotation_deg_ref(p["pred_pose"], p["gt_pose"]), abs=1e-3
        )
        ref_pose = np.linalg.inv(p["pred_rel_pose"]) @ np.asarray(p["pred_pose"])
        gt_rel = np.asarray(p["gt_pose"]) @ np.linalg.inv(ref_pose)  # pred = rel T_ref
        assert np.allclose(gt_rel, p["gt_rel_pose"], atol=1e-5)
        by_obj.setdefault(p["obj_id"], []).append(p)
    table = {r["label"]: r for r in summary["table"]["rows"] + summary["table"]["summary"]}
    per_object_01d, per_object_auc = [], []
    for obj_id, group in by_obj.items():
        d = group[0]["diameter_m"]
        recall = np.mean([p["adds_01d_m"] <= 0.1 * d for p in group])
        auc = vocap_ref([p["add_m"] for p in group])
        row = table[f"obj_{obj_id:06d}"]["values"]
        assert row["ADD(S)-0.1d"] == pytest.approx(recall)
        assert row["ADD AUC"] == pytest.approx(auc, abs=1e-9)
        per_object_01d.append(recall)
        per_object_auc.append(auc)
    assert table["mean"]["values"]["ADD(S)-0.1d"] == pytest.approx(np.mean(per_object_01d))
    assert table["pooled"]["values"]["ADD AUC"] == pytest.approx(
        vocap_ref([p["add_m"] for p in pairs]), abs=1e-9
    )
    ar = [np.mean([p["ar_mssd"], p["ar_mspd"], p["ar_vsd"]]) for p in pairs]
    assert table["mean"]["values"]["AR"] == pytest.approx(
        np.mean(
            [
                np.mean([a for a, p in zip(ar, pairs, strict=True) if p["obj_id"] == o])
                for o in by_obj
            ]
        )
    )
    with open(out / SYNTHETIC_BOP_CSV) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 5
    for row, p in zip(rows, pairs, strict=True):
        R = np.array(row["R"].split(), float).reshape(3, 3)
        t = np.array(row["t"].split(), float)
        assert np.allclose(R, np.asarray(p["pred_pose"])[:3, :3], atol=1e-6)
        assert np.allclose(t, 1000.0 * np.asarray(p["pred_pose"])[:3, 3], atol=1e-3)
        assert int(row["obj_id"]) == p["obj_id"] and float(row["score"]) == pytest.approx(
            p["inlier_ratio"], abs=1e-6
        )
    assert "One2Any (paper)" not in (out / reports.REPORT_MD).read_text()  # no paper table


def test_vsd_matches_a_hand_derived_case():
    # 10 x 10 camera: GT surface at 1 m on columns 2..5, estimate at 1.02 m on columns 4..7.
    K = np.array([[100.0, 0, 4.5], [0, 100.0, 4.5], [0, 0, 1]])
    gt = np.zeros((10, 10))
    gt[:, 2:6] = 1.0
    est = np.zeros((10, 10))
    est[:, 4:8] = 1.02
    test = gt.copy()
    # V = GT columns 2..5 (40 px). V^: est columns 4, 5 are visible (behind the test surface
    # by 20 mm > 15 mm, but V and est > 0 there); columns 6, 7 have no test depth -> visible.
    # Union = columns 2..7 (60 px), intersection = columns 4, 5 (20 px) with |dist diff| =
    # 20 mm x ray factor; diameter 0.1 m -> misalignment ~0.2 d.
    errors = vsd_from_depths(est, gt, test, K, 0.1, taus=(0.1, 0.3))
    assert errors == pytest.approx([(20 + 40) / 60, 40 / 60])
    assert vsd_from_depths(gt, gt, test, K, 0.1, taus=(0.05,)) == pytest.approx([0.0])


def test_bop_csv_has_row_major_rotation_translation_in_mm_and_one_time_per_image(tmp_path):
    pose = np.eye(4)
    pose[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    pose[:3, 3] = [0.01, -0.02, 0.5]
    results = [
        {
            "scene_id": 3,
            "im_id": 7,
            "obj_id": 5,
            "inlier_ratio": 0.9,
            "pred_pose": pose.tolist(),
            "time_s": 0.25,
        },
        {
            "scene_id": 3,
            "im_id": 7,
            "obj_id": 6,
            "inlier_ratio": 0.5,
            "pred_pose": pose.tolist(),
            "time_s": 0.5,
        },
    ]
    path = tmp_path / "r.csv"
    reports.write_bop_csv(path, results)
    lines = path.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    fields = next(csv.reader([lines[1]]))
    assert fields[:3] == ["3", "7", "5"]
    assert [float(v) for v in fields[4].split()] == [0, -1, 0, 1, 0, 0, 0, 0, 1]
    assert [float(v) for v in fields[5].split()] == pytest.approx([10.0, -20.0, 500.0])
    assert float(fields[6]) == pytest.approx(0.75)  # summed over the image's estimates


def test_unknown_dataset_lists_the_known_ones(capsys):
    assert _eval_module().main(["--dataset", "lm2"]) == 2
    err = capsys.readouterr().err
    assert "unknown dataset 'lm2'" in err
    assert all(name in err for name in known_protocols())


def test_missing_checkpoint_is_a_clear_error(tmp_path, capsys):
    assert _eval_module().main(["--checkpoint", str(tmp_path / "nothing")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_checkpoint_not_matching_the_config_names_first_parameter_and_both_shapes(tmp_path):
    ckpt = write_random_checkpoint(tmp_path / "ckpt", tiny())
    with pytest.raises(ValueError) as err:
        load_model(ckpt, tiny(embed_dim=32))
    first = str(err.value).split("first mismatch: ")[1].splitlines()[0]
    assert (
        first
        == "batch_stats/decoder/conv_layers_1/mean: checkpoint (16,) float32 vs model (32,) float32"
    )


def test_train_work_directory_restores_latest_step_params_and_checks_the_config(tmp_path):
    cfg = small_experiment()
    variables = host_init(cfg.model, seed=1)
    state = {
        "train": {
            "step": np.int32(3),
            "params": variables["params"],
            "batch_stats": variables["batch_stats"],
            "opt_state": {},
        },
        "rng": np.zeros(2, np.uint32),
    }
    ckpt = Checkpointer(tmp_path / "run" / "checkpoints", max_to_keep=2, async_save=False)
    ckpt.save(3, state, {"epoch": 0}, to_dict(cfg))
    ckpt.close()
    loaded = load_model(tmp_path / "run")
    assert loaded.step == 3 and loaded.experiment == cfg
    leaf = variables["params"]["roc_head"]
    got = loaded.variables["params"]["roc_head"]
    first = sorted(leaf)[0]
    assert np.array_equal(np.asarray(got[first]["kernel"]), leaf[first]["kernel"])
    with pytest.raises(ValueError, match="first mismatch"):
        load_model(tmp_path / "run", tiny(embed_dim=32))


def test_linemod_protocol_on_a_bop_folder_with_the_oracle_quotes_the_paper(tmp_path):
    # A BOP-format folder written from held-out synthetic scenes (ids 13-15 are LINEMOD's
    # iron, lamp, phone): 2 scenes x 3 views, the first view of each object is the reference
    # and every view (reference included) a query; official test crop (1.5, padded).
    cfg = small_experiment(num_heldout_pairs=4)
    source = SyntheticPairSource(cfg.data.synthetic, "heldout")
    write_bop_dataset(source, tmp_path / "lm", 2, 3, split_dir="test", depth_scale=0.1)
    request = EvalRequest(
        dataset="linemod",
        data_root=str(tmp_path / "lm"),
        workdir=str(tmp_path / "out"),
        batch_size=1,
        progress=False,
        num_overlays=1,
    )
    summary = evaluate(request, predictor=oracle_predictor)
    assert summary["num_pairs"] == 6 and summary["num_invalid"] == 0
    assert summary["protocol"]["crop_ratio"] == 1.5 and summary["protocol"]["crop_mode"] == "test"
    mean = next(r for r in summary["table"]["summary"] if r["label"] == "mean")
    assert mean["values"]["ADD(S)-0.1d"] == 1.0
    pairs = json.loads((tmp_path / "out" / reports.RESULTS_JSON).read_text())["pairs"]
    assert sum(p["ref_im_id"] == p["im_id"] for p in pairs) == 2  # the reference is a query
    report = (tmp_path / "out" / reports.REPORT_MD).read_text()
    paper_row = next(line for line in report.splitlines() if line.startswith("| One2Any (paper)"))
    assert "| 52.6 |" in paper_row  # the paper's LINEMOD mean
    header = next(line for line in report.splitlines() if line.startswith("| method |"))
    names = {get_protocol("linemod").object_name(p["obj_id"]) for p in pairs}
    assert all(name in header for name in names)
    # our row says which metrics it used; beside the paper's numbers a default-mode row is
    # labelled as not like for like, an official-mode row as the same rules
    assert "| o2a-jax (this run, default metrics) |" in report
    assert reports.PAPER_COMPARISON_NOTE["default"] in report
    official = scoring.summary_table(pairs, get_protocol("linemod"), "official")
    text = reports.markdown_report(summary, official, get_protocol("linemod"))
    assert "| o2a-jax (this run, official metrics) |" in text
    assert reports.PAPER_COMPARISON_NOTE["official"] in text
    assert reports.PAPER_COMPARISON_NOTE["default"] not in text


def test_progress_bar_shows_count_rate_eta_and_counters():
    stream = io.StringIO()
    now = [100.0]
    bar = ProgressBar(11, stream=stream, min_interval=0.0, log_interval=0.0, clock=lambda: now[0])
    bar.update(1)
    now[0] += 2.0  # 2 s later: 4 more pairs -> 2 pairs/s
    bar.update(4, invalid=1, skipped=2)
    line = stream.getvalue().splitlines()[-1]
    assert line.startswith("[###########-------------] 5/11 pairs")
    assert "| 2.0 pairs/s | ETA 0:03 | invalid 1 | skipped 2 |" in line


def test_solver_and_metrics_mode_are_chosen_independently(tmp_path):
    # --metrics-mode official alone takes the official solver (the official pipeline);
    # --solver overrides it either way, and the reports record both choices.
    cfg = small_experiment(num_heldout_pairs=2)
    cases = {
        "both_official": (None, True),
        "official_metrics_default_solver": (SolverSettings(official=False), False),
    }
    for name, (solver, want_official) in cases.items():
        summary = evaluate(
            _request(tmp_path, name, metrics_mode="official", solver=solver),
            predictor=oracle_predictor,
            synthetic_data=cfg.data,
        )
        saved = json.loads((tmp_path / name / reports.RESULTS_JSON).read_text())["summary"]
        assert summary["solver"]["official"] is want_official, name
        assert saved["solver"]["official"] is want_official and saved["metrics_mode"] == "official"
    default = evaluate(
        _request(tmp_path, "default_metrics_official_solver", solver=SolverSettings(official=True)),
        predictor=oracle_predictor,
        synthetic_data=cfg.data,
    )
    assert default["solver"]["official"] is True and default["metrics_mode"] == "default"


def test_official_mode_renders_vsd_from_the_float16_poses(monkeypatch):
    # [O2A] the official evaluator casts poses to float16 (translation to mm in float16) before
    # MSSD, MSPD and VSD; VSD must get those poses in official mode, the exact ones otherwise.
    from types import SimpleNamespace

    from o2a_jax.data.pairs import View
    from o2a_jax.eval import metric_registry, scoring

    seen = []
    monkeypatch.setattr(
        metric_registry,
        "vsd_error",
        lambda r, m, est, gt, *a: seen.append((est, gt)) or np.zeros(10),
    )
    rng = np.random.default_rng(0)
    est = np.tile(np.eye(4), (2, 1, 1))
    est[:, :3, 3] = rng.uniform(-0.1, 0.1, (2, 3)) + [0, 0, 0.712345]
    gt = est.copy()
    gt[:, 0, 3] += 0.0012345
    K = np.array([[500.0, 0, 32], [0, 500, 24], [0, 0, 1]])
    view = View(np.zeros((48, 64, 3)), np.ones((48, 64)), np.ones((48, 64), bool), K, np.eye(4))
    group = [SimpleNamespace(query_view=view, record={"query_K_full": K, "ref_K_full": K})] * 2
    model = scoring.ObjectModel(1, rng.uniform(-0.05, 0.05, (30, 3)), 0.1, None, mesh=object())
    protocol = SimpleNamespace(metrics=("ar",))
    for mode in ("official", "default"):
        seen.clear()
        pairs = metric_registry.ObjectPairs(group, est, gt, model, protocol, mode, object())
        metric_registry.METRICS["ar"].per_pair(pairs)
        for row, (e, g) in enumerate(seen):
            if mode == "official":
                for got, exact in ((e, est[row]), (g, gt[row])):
                    want = exact.astype(np.float16)
                    want[:3, 3] = want[:3, 3] * np.float16(1000)
                    want = want.astype(np.float64)
                    want[:3, 3] /= 1000
                    np.testing.assert_array_equal(got, want)
                assert np.abs(e - est[row]).max() > 1e-5  # the rounding is really there
            else:
                np.testing.assert_array_equal(e, est[row])
                np.testing.assert_array_equal(g, gt[row])
        assert len(seen) == 2
