"""train.py then eval.py, as a user runs them: a 3-step tiny training run, evaluated on the
held-out synthetic objects; every output file exists, every summary number of results.json
and report.md is recomputed in float64 numpy from the per-pair results, and neither command
logs a warning or an error (a healthy run gives the user nothing to act on).

One of the slowest tests of the suite (two subprocesses, each compiling the tiny model); it is
the only one running the two command lines back to back. The model has no UNet attention
(about half the compile time of both programs on CPU) and both compile with XLA's
`JAX_DISABLE_MOST_OPTIMIZATIONS`: nothing checked here depends on either.
"""

from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest
from helpers.metric_refs import add_ref, adds_ref, rotation_deg_ref, transform, vocap_ref
from helpers.reference_paths import REPO

from o2a_jax.config import from_dict
from o2a_jax.data.synthetic.generator import SyntheticPairSource
from o2a_jax.eval import reports
from o2a_jax.eval.synthetic_source import MODEL_POINTS
from o2a_jax.experiment import ExperimentConfig

BOP_CSV = "o2a_synthetic-heldout.csv"  # METHOD_DATASET-SPLIT.csv of the default run
STEPS = 3
MAX_PAIRS = 8
NUM_OVERLAYS = 6  # eval.py's default
THETAS = np.arange(1, 11) * 0.05  # MSSD / VSD thresholds (fractions of the diameter)
MSPD_PX = np.arange(1, 11) * 5.0  # px at a 640-pixel-wide image
DEGREE_CM = ((5, 5), (10, 5), (15, 5), (10, 10))


def _python(
    script: str, args: list[str], timeout: int, devices: int = 1
) -> subprocess.CompletedProcess:
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        JAX_DISABLE_MOST_OPTIMIZATIONS="1",
        XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
    )
    out = subprocess.run(
        [sys.executable, str(REPO / script), *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert out.returncode == 0, f"{script} failed:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    return out


NOISE = re.compile(r"\b(WARNING|ERROR|CRITICAL)\b|^[EWF]\d{4} ")  # logging and absl/C++ lines


def _noisy_lines(stderr: str) -> list[str]:
    """The warning and error lines of a command's stderr (logging's and absl's C++ format)."""
    return [line for line in stderr.splitlines() if NOISE.search(line)]


def _table_reference(pairs: list[dict]) -> dict[str, dict[str, float]]:
    """{row label: {column: value}} of the synthetic protocol's table, from the per-pair results:
    per object, "mean" (mean over objects) and "pooled" (all pairs at once)."""

    def entries(group: list[dict]) -> dict[str, float]:
        row = {
            "ADD(S)-0.1d": np.mean([_err(p, "adds_01d_m") <= 0.1 * p["diameter_m"] for p in group]),
            "ADD AUC": vocap_ref([_err(p, "add_m") for p in group]),
            "ADD-S AUC": vocap_ref([_err(p, "adds_m") for p in group]),
        }
        for n, m in DEGREE_CM:
            hits = [_err(p, "rot_deg") <= n and _err(p, "trans_cm") <= m for p in group]
            row[f"{n}°{m} cm"] = np.mean(hits)
        for column in ("AR", "AR_MSSD", "AR_MSPD", "AR_VSD"):
            row[column] = np.mean([p[column.lower()] for p in group])
        return row

    by_obj: dict[int, list[dict]] = {}
    for p in pairs:
        by_obj.setdefault(p["obj_id"], []).append(p)
    table = {f"obj_{o:06d}": entries(g) for o, g in sorted(by_obj.items())}
    columns = next(iter(table.values()))
    table["mean"] = {c: float(np.mean([table[f"obj_{o:06d}"][c] for o in by_obj])) for c in columns}
    table["pooled"] = entries(pairs)  # per-pair means and AUCs over all pairs at once
    return table


def _err(p: dict, key: str) -> float:
    """An error of results.json; a failed target's errors are null there (+inf)."""
    return np.inf if p[key] is None else p[key]


def _check_pair(p: dict, points: np.ndarray) -> None:
    """One pair's errors recomputed from its poses, and its AR parts from its errors; a failed
    target (the solver found no pose) is an error in every metric."""
    if not p["scored"]:
        assert not p["valid"] and p["failure"] == "solver_failed"
        assert all(p[k] is None for k in ("add_m", "adds_m", "adds_01d_m", "rot_deg", "trans_cm"))
        assert p["add_01d_correct"] == 0 and p["ar"] == p["ar_vsd"] == 0.0
        assert all(p[f"{n}deg{m}cm"] == 0 for n, m in DEGREE_CM)
        return
    pred, gt = np.asarray(p["pred_pose"]), np.asarray(p["gt_pose"])
    assert p["add_m"] == pytest.approx(add_ref(pred, gt, points), rel=1e-4, abs=1e-7)
    assert p["adds_m"] == pytest.approx(adds_ref(pred, gt, points), rel=1e-4, abs=1e-7)
    if p["symmetric"]:  # ADD-S in either direction (the metric mode decides which)
        both = (adds_ref(pred, gt, points), adds_ref(gt, pred, points))
        assert min(abs(p["adds_01d_m"] - v) for v in both) < 1e-6
    else:
        assert p["adds_01d_m"] == pytest.approx(p["add_m"], rel=1e-6)
        mssd = 1000.0 * np.linalg.norm(transform(pred, points) - transform(gt, points), axis=1)
        assert p["mssd_mm"] == pytest.approx(mssd.max(), rel=1e-4)
    assert p["add_01d_correct"] == int(p["adds_01d_m"] <= 0.1 * p["diameter_m"])
    assert p["rot_deg"] == pytest.approx(rotation_deg_ref(pred, gt), abs=1e-3)
    assert p["trans_cm"] == pytest.approx(100.0 * np.linalg.norm(pred[:3, 3] - gt[:3, 3]))
    d_mm = 1000.0 * p["diameter_m"]
    vsd = np.asarray(p["vsd"], np.float64)
    parts = [
        np.mean(p["mssd_mm"] < THETAS * d_mm),
        np.mean(p["mspd_px"] < MSPD_PX * p["image_width"] / 640),
        np.mean(vsd[:, None] < THETAS[None, :]),
    ]
    for name, value in zip(("ar_mssd", "ar_mspd", "ar_vsd"), parts, strict=True):
        assert p[name] == pytest.approx(value)
    assert p["ar"] == pytest.approx(np.mean(parts))
    for n, m in DEGREE_CM:
        assert p[f"{n}deg{m}cm"] == int(p["rot_deg"] <= n and p["trans_cm"] <= m)


@pytest.mark.slow
def test_train_py_checkpoint_evaluated_by_eval_py_writes_every_file_and_numbers_recompute(
    tmp_path,
):
    work = tmp_path / "train"
    overrides = {
        "train.steps": STEPS,
        "train.global_batch_size": 2,
        "train.checkpoint_every": STEPS,
        "train.log_every": 1,
        "train.compile_cache_dir": str(tmp_path / "xla_cache"),
        "model.unet_attention_resolutions": "[]",
    }
    sets = [arg for k, v in overrides.items() for arg in ("--set", f"{k}={v}")]
    # trained on 2 devices (ZeRO-split optimizer state in the checkpoint), evaluated on 1
    trained = _python("train.py", ["--workdir", str(work), *sets], timeout=900, devices=2)
    assert _noisy_lines(trained.stderr) == []
    logged = [json.loads(line) for line in (work / "metrics.jsonl").read_text().splitlines()]
    steps = [r for r in logged if "loss" in r]
    assert [r["step"] for r in steps] == [1, 2, 3]
    assert all(np.isfinite(r["loss"]) for r in steps)
    assert (work / "checkpoints" / str(STEPS)).is_dir()

    out = tmp_path / "eval"
    args = ["--checkpoint", str(work), "--workdir", str(out), "--max-pairs", str(MAX_PAIRS)]
    evaluated = _python("eval.py", args, timeout=900)
    # e.g. orbax's "Metadata file does not exist" / "found but could not be restored"
    assert _noisy_lines(evaluated.stderr) == []
    printed = evaluated.stdout

    written = sorted(p for p in out.rglob("*") if p.is_file())
    assert f"reports written to {out}: {len(written)} files" in printed
    expected = (
        [reports.RESULTS_JSON, reports.REPORT_MD, BOP_CSV]
        + list(reports.CURVE_FILES)
        + list(reports.HIST_FILES)
    )
    for name in expected:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    overlays = sorted((out / reports.OVERLAY_DIR).glob("*.png"))
    assert len(overlays) == NUM_OVERLAYS and len(written) == len(expected) + NUM_OVERLAYS

    data = json.loads((out / reports.RESULTS_JSON).read_text())
    summary, pairs = data["summary"], data["pairs"]
    assert summary["dataset"] == "synthetic" and summary["model"] == "One2Any"
    assert summary["step"] == STEPS and str(work) in summary["checkpoint"]
    assert summary["num_pairs"] == len(pairs) == MAX_PAIRS
    assert summary["num_invalid"] == sum(not p["valid"] for p in pairs)
    assert summary["num_scored"] == sum(p["scored"] for p in pairs)
    assert summary["failed_by_reason"] == (
        {"solver_failed": summary["num_invalid"]} if summary["num_invalid"] else {}
    )

    # The held-out objects of the run's own config, never seen in training.
    config = from_dict(ExperimentConfig, json.loads((work / "config.json").read_text()))
    heldout = set(config.data.synthetic.split_ids("heldout"))
    assert {p["obj_id"] for p in pairs} <= heldout
    assert not heldout & set(config.data.synthetic.split_ids("train"))
    generator = SyntheticPairSource(config.data.synthetic, "heldout")
    for p in pairs:
        points = generator.model_points(p["obj_id"], MODEL_POINTS).astype(np.float64)
        _check_pair(p, points)

    reference = _table_reference(pairs)
    table = summary["table"]
    rows = {r["label"]: r for r in table["rows"] + table["summary"]}
    assert list(rows) == list(reference)
    assert table["columns"] == list(reference["mean"])
    report = (out / reports.REPORT_MD).read_text().splitlines()
    for label, values in reference.items():
        assert rows[label]["values"] == pytest.approx(values, abs=1e-12), label
        count = rows[label]["count"]
        expected_count = sum(f"obj_{p['obj_id']:06d}" == label for p in pairs)
        assert count == (expected_count if label.startswith("obj_") else len(pairs))
        shown = f"**{label}**" if label in ("mean", "pooled") else label
        cells = " | ".join(f"{100 * v:.1f}" for v in values.values())
        assert f"| {shown} | {count} | {cells} |" in report, label
    assert re.search(r"^- checkpoint: train work dir .* step 3$", "\n".join(report), re.M)

    with open(out / BOP_CSV) as f:
        csv_rows = list(csv.DictReader(f))
    scored = [p for p in pairs if p["scored"]]
    assert len(csv_rows) == len(scored)
    for row, p in zip(csv_rows, scored, strict=True):
        R = np.array(row["R"].split(), float).reshape(3, 3)
        t = np.array(row["t"].split(), float)
        assert np.allclose(R, np.asarray(p["pred_pose"])[:3, :3], atol=1e-6)
        assert np.allclose(t, 1000.0 * np.asarray(p["pred_pose"])[:3, 3], atol=1e-3)
