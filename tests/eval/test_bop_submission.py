"""The BOP results file eval.py writes is a BOP challenge submission (issue 28), checked by rules
written from the BOP results format's documentation (the BOP toolkit is not a dependency):

- name `METHOD_DATASET-SPLIT.csv` (the toolkit splits the stem at `_`, then at `-`: method,
  dataset, split, optional split type), DATASET a BOP dataset name;
- header `scene_id,im_id,obj_id,score,R,t,time`; R 9 numbers row-major, a proper rotation
  (orthonormal, det +1); t 3 numbers in mm; time in seconds, the same on every row of an image;
- one row per target instance: `inst_count` rows for each entry of test_targets_bop19.json.

The time is the compiled program's: the first batch runs once before, discarded, and the
compilation is reported apart (results.json, report.md).
"""

from __future__ import annotations

import csv
import json
import time
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from helpers.bop_folders import CROWDED, KW, write_bop_folder, write_targets
from helpers.eval_helpers import reference_pose_outputs

from o2a_jax.cli import evaluate as evaluate_cli
from o2a_jax.command import EXIT_BAD_INPUT
from o2a_jax.eval import reports
from o2a_jax.eval.metric_registry import AR_WITHOUT_VSD, metric_intrinsics
from o2a_jax.eval.pipeline import EvalRequest, evaluate, with_metrics
from o2a_jax.eval.protocols import get_protocol, known_protocols
from o2a_jax.eval.runner import run_pairs
from o2a_jax.eval.sources import open_dataset_source
from o2a_jax.inference.predictors import oracle_predictor
from o2a_jax.inference.session import InferenceSession

BOP_HEADER = ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]
BOP_DATASETS = {"lm", "lmo", "tless", "ycbv", "tyol", "synthetic", "real275"}
"""BOP names of the protocols' datasets (synthetic and real275 are no BOP datasets: their own
names)."""
TARGETS = [(1, 0, 1, 1), (1, 4, 1, 2), (1, 6, 2, 1)]  # (scene, image, object, inst_count)


def parse_bop_name(name: str) -> tuple[str, str, str, str | None]:
    """(method, dataset, split, split type) of a results file name, parsed as the BOP toolkit
    does; AssertionError where the toolkit could not."""
    stem, ext = name.rsplit(".", 1)
    assert ext == "csv", name
    method, dataset_info = stem.split("_")  # exactly one `_`
    parts = dataset_info.split("-")
    assert method and 2 <= len(parts) <= 3 and all(parts), name
    return method, parts[0], parts[1], parts[2] if len(parts) == 3 else None


def read_bop_csv(path: Path) -> list[dict[str, str]]:
    """The rows of a BOP results file, after checking its header and every row's format."""
    with path.open(newline="") as f:
        reader = csv.reader(f)
        assert next(reader) == BOP_HEADER
        rows = [dict(zip(BOP_HEADER, row, strict=True)) for row in reader]
    for row in rows:
        assert all(row[k].isdigit() for k in ("scene_id", "im_id", "obj_id")), row
        R = np.array(row["R"].split(), float)
        t = np.array(row["t"].split(), float)
        assert R.shape == (9,) and t.shape == (3,), row
        R = R.reshape(3, 3)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) == pytest.approx(1)
        assert float(row["time"]) > 0 and np.isfinite(float(row["score"]))
    return rows


def _evaluate_crowded(tmp_path: Path, **request) -> tuple[dict, Path]:
    """(summary, output folder) of LINEMOD on the CROWDED folder with TARGETS, ROC oracle."""
    root = write_bop_folder(tmp_path / "lm", CROWDED)
    write_targets(root / "test_targets_bop19.json", TARGETS)
    out = tmp_path / "out"
    summary = evaluate(
        EvalRequest(
            dataset="linemod", data_root=str(root), workdir=str(out), batch_size=2,
            progress=False, num_overlays=0, **request,
        ),
        predictor=oracle_predictor,
    )  # fmt: skip
    return summary, out


def test_linemod_run_writes_a_bop_named_file_with_one_row_per_target_instance(tmp_path):
    summary, out = _evaluate_crowded(tmp_path)
    assert summary["num_failed"] == 0
    name = reports.bop_csv_name(get_protocol("linemod"))
    assert name == "o2a_lm-test.csv" and parse_bop_name(name) == ("o2a", "lm", "test", None)
    assert str(out / name) in summary["files"]
    assert not (out / "results_bop.csv").exists()
    rows = read_bop_csv(out / name)
    count = Counter((int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"])) for r in rows)
    assert count == {(s, i, o): n for s, i, o, n in TARGETS}
    times = {}
    for r in rows:
        times.setdefault((r["scene_id"], r["im_id"]), set()).add(r["time"])
    assert all(len(t) == 1 for t in times.values())  # one time per image
    assert len(rows) == 4 and len(times) == 3  # image 4 holds two rows
    pairs = json.loads((out / reports.RESULTS_JSON).read_text())["pairs"]
    for row, p in zip(rows, pairs, strict=True):
        pose = np.asarray(p["pred_pose"], np.float64)
        assert np.allclose(np.array(row["R"].split(), float), pose[:3, :3].reshape(-1), atol=1e-7)
        assert np.allclose(np.array(row["t"].split(), float), 1000.0 * pose[:3, 3], atol=1e-5)


def test_method_name_names_the_file_and_an_underscore_or_empty_name_is_refused(tmp_path, capsys):
    summary, out = _evaluate_crowded(tmp_path, method_name="myMethod-v2")
    assert (out / "myMethod-v2_lm-test.csv").is_file()
    assert [Path(f).name for f in summary["files"] if f.endswith(".csv")] == [
        "myMethod-v2_lm-test.csv"
    ]
    for bad in ("my_method", ""):
        code = evaluate_cli.main(["--method-name", bad, "--workdir", str(tmp_path / "bad")])
        assert code == EXIT_BAD_INPUT
        err = capsys.readouterr().err
        assert "--method-name: expected a non-empty name without '_'" in err and repr(bad) in err
        assert not (tmp_path / "bad").exists()
        with pytest.raises(ValueError, match="--method-name"):
            reports.bop_csv_name(get_protocol("lmo"), bad)


def test_every_protocol_names_a_file_the_bop_toolkit_parses():
    names = {p: reports.bop_csv_name(get_protocol(p)) for p in known_protocols()}
    parsed = {p: parse_bop_name(n) for p, n in names.items()}
    assert all(method == "o2a" and ds in BOP_DATASETS for method, ds, _, _ in parsed.values())
    assert names["lmo"] == "o2a_lmo-test.csv"
    assert names["ycbv_tracking"] == names["ycbv"] == "o2a_ycbv-test.csv"
    assert parsed["tless"] == ("o2a", "tless", "test", "primesense")  # split test_primesense
    assert names["tyol"] == "o2a_tyol-test.csv"


def _slow_first_call_step(calls: list[int], first_s: float, then_s: float):
    """A stand-in pose step whose first call takes `first_s` (a compile), later `then_s`."""

    def step(variables, batch, key):
        time.sleep(first_s if not calls else then_s)
        calls.append(batch["ref_pose"].shape[0])
        return reference_pose_outputs(batch)

    return step


def test_pair_times_exclude_the_first_calls_compilation_which_is_reported_apart(tmp_path):
    root = write_bop_folder(tmp_path / "lm", CROWDED)
    write_targets(root / "test_targets_bop19.json", TARGETS)
    pairs, _ = open_dataset_source(get_protocol("linemod"), root, settings=KW)
    calls: list[int] = []
    session = InferenceSession(_slow_first_call_step(calls, 0.5, 0.02), batch_size=2)
    run = run_pairs(pairs, session, progress=False)
    assert len(calls) == -(-len(pairs) // 2) + 1  # the first batch once more, as the warm-up
    assert len(run.outcomes) == len(pairs)
    assert all(0.01 <= o.time_s < 0.2 for o in run.outcomes)  # 0.02 s per call of 2 pairs
    assert run.warmup_s >= 0.5 and run.compile_s == pytest.approx(
        run.warmup_s - 2 * run.outcomes[0].time_s
    )
    assert run.compile_s >= 0.4


def test_results_json_and_report_give_the_compilation_apart_from_the_pair_times(tmp_path):
    summary, out = _evaluate_crowded(tmp_path)
    saved = json.loads((out / reports.RESULTS_JSON).read_text())["summary"]
    assert saved["warmup_s"] == summary["warmup_s"] > 0
    assert saved["compile_s"] == summary["compile_s"] >= 0
    assert saved["warmup_s"] >= saved["compile_s"]
    report = (out / reports.REPORT_MD).read_text()
    assert "the compiled program, compilation excluded" in report
    assert f"of which compilation {1000 * saved['compile_s']:.1f} ms" in report


def test_metrics_flag_adds_the_bop_ar_to_linemod_and_the_report_columns_follow(tmp_path):
    summary, out = _evaluate_crowded(tmp_path, metrics=("ar", "add_01d"))
    columns = summary["table"]["columns"]
    assert "ADD(S)-0.1d" in columns and AR_WITHOUT_VSD.name in columns  # cubes: no mesh, no VSD
    pairs = json.loads((out / reports.RESULTS_JSON).read_text())["pairs"]
    assert all(p["mspd_px"] is not None and p["ar_mssd"] == 1.0 for p in pairs)  # the oracle
    report = (out / reports.REPORT_MD).read_text()
    assert f"| {AR_WITHOUT_VSD.name} |" in report
    assert with_metrics(get_protocol("lmo"), ("ar", "ar")).metrics == ("add_01d", "ar")
    with pytest.raises(ValueError, match=r"--metrics: unknown metric\(s\) \['vsd'\]; known"):
        with_metrics(get_protocol("lmo"), ("vsd",))
    with pytest.raises(SystemExit):
        evaluate_cli.parse_args(["--metrics", "vsd"])
    assert evaluate_cli.parse_args(["--metrics", "ar", "nm_cm"]).metrics == ["ar", "nm_cm"]


@pytest.mark.parametrize(("mode", "key"), [("default", "query_K_full"), ("official", "ref_K_full")])
def test_mspd_and_vsd_project_with_the_query_k_by_default_and_the_reference_k_in_official(
    mode, key
):
    """The BOP toolkit uses each image's own K; the official evaluator the reference's."""
    record = {"query_K_full": np.diag([600.0, 610.0, 1.0]), "ref_K_full": np.diag([500.0, 510, 1])}
    outcome = SimpleNamespace(record=record)
    np.testing.assert_array_equal(metric_intrinsics(outcome, mode), record[key])
