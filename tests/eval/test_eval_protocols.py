"""The YCB-V, YCB-V tracking, Real275 and Toyota-Light protocols end to end, with ROC oracles.

Each test writes a small dataset in the protocol's format from held-out synthetic objects 16
and 21 (YCB-V's wood block and foam brick: the whole "blocks" group) and runs `evaluate` (the
library behind eval.py) twice: with the GT-ROC oracle (exact poses) and with `rotated_oracle`
(a known rotation error per pair, so the tables are not all 100%). It checks the protocol's
reference / pair selection, recomputed from the dataset files alone; the oracle's near-zero
errors; the report files; and every summary number of results.json / report.md recomputed in
float64 numpy from the per-pair JSON (VOCap AUC by its step-curve definition, AR from the
per-pair MSSD / MSPD / VSD errors; evaluation.md §3 and 6). YCB-V tracking also runs a random-weight
tiny model and counts the reference encodings (one per video).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import pickle
import re
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.eval_helpers import reference_pose_outputs, small_experiment, write_random_checkpoint
from helpers.metric_refs import add_ref, adds_ref, transform, vocap_ref

from o2a_jax.data.readers.ply import read_ply, write_ply
from o2a_jax.data.readers.real275 import REAL275_K
from o2a_jax.data.synthetic.bop_export import write_bop_dataset
from o2a_jax.data.synthetic.generator import SyntheticPairSource
from o2a_jax.eval import reports
from o2a_jax.eval.pipeline import EvalRequest, evaluate
from o2a_jax.eval.protocols import YCBV_GROUPS, get_protocol
from o2a_jax.eval.runner import run_pairs
from o2a_jax.eval.sources import open_dataset_source
from o2a_jax.geometry.pose import random_rotation, rotation_matrix
from o2a_jax.inference.predictors import oracle_predictor
from o2a_jax.inference.session import InferenceSession
from o2a_jax.models.one2any import One2Any

OBJECTS = (16, 21)
EXPECTED_FILES = (
    [reports.RESULTS_JSON, reports.REPORT_MD] + list(reports.CURVE_FILES) + list(reports.HIST_FILES)
)
THETAS = np.arange(1, 11) * 0.05  # MSSD / VSD thresholds (fractions of the diameter)
MSPD_PX = np.arange(1, 11) * 5.0  # px at a 640-pixel-wide image


# ------------------------------------------------------------------------------ datasets
@pytest.fixture(scope="module")
def experiment():
    """configs/tiny with held-out objects 16 and 21 (no symmetries) and 4 held-out scenes.

    Reference and query views differ by 2-10 degrees and nothing occludes the object: the test
    loaders clip the query ROC to the reference's box (evaluation.md §8.2), so the GT-ROC oracle is
    exact only where the query sees no surface the reference missed.
    """
    cfg = small_experiment(num_heldout_pairs=4)
    synthetic = dataclasses.replace(
        cfg.data.synthetic,
        num_objects=21,
        heldout_ids=OBJECTS,
        symmetric_fraction=0.0,
        view_angle_min_deg=2.0,
        view_angle_max_deg=10.0,
        num_distractors=0,
        occluders=False,
    )
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, synthetic=synthetic))


@pytest.fixture(scope="module")
def heldout(experiment):
    source = SyntheticPairSource(experiment.data.synthetic, "heldout")
    for obj_id in OBJECTS:  # the MSSD / MSPD recomputation below uses no symmetry
        info = source.object_info(obj_id).models_info
        assert "symmetries_discrete" not in info and "symmetries_continuous" not in info
    return source


@pytest.fixture(scope="module")
def ycbv_root(heldout, tmp_path_factory):
    """BOP folder: 4 scenes ("videos") x 2 frames; scene 1 has no annotation in frame 0, so its
    first annotated frame is frame 1."""
    root = tmp_path_factory.mktemp("ycbv")
    split = write_bop_dataset(heldout, root, 4, 2, split_dir="test", depth_scale=0.1)
    for name in ("scene_gt.json", "scene_gt_info.json"):
        path = split / "000001" / name
        data = json.loads(path.read_text())
        data["0"] = []
        path.write_text(json.dumps(data))
    return root


def first_frame_pairs(split: Path) -> list[tuple[int, int, int, int]]:
    """(scene, reference frame, query frame, obj) of YCB-V's rule from the JSON files alone:
    per (scene, object) the first frame (scene_camera order) annotating it is the reference,
    every frame annotating it a query (the reference included)."""
    out = []
    for scene_dir in sorted(split.iterdir()):
        cams = json.loads((scene_dir / "scene_camera.json").read_text())
        gts = json.loads((scene_dir / "scene_gt.json").read_text())
        first: dict[int, int] = {}
        for im in cams:
            for gt in gts.get(im, []):
                ref = first.setdefault(gt["obj_id"], int(im))
                out.append((int(scene_dir.name), ref, int(im), gt["obj_id"]))
    return out


def _small_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """Rotation by a uniform angle in [0, max_deg] about a random axis."""
    return rotation_matrix(rng.normal(size=3), np.radians(rng.uniform(0.0, max_deg)))


def write_real275(heldout: SyntheticPairSource, root: Path) -> list[str]:
    """A 2-scene Real275 (NOCS real_test) folder in the reader's layout (evaluation.md §10.4, 10.5)
    with both objects in every image, and its cross-scene pair list; returns the list lines.

    Each object's rotation varies by at most 8 degrees between images (see `experiment`).
    gt_RTs hold s R | t (NOCS scale s); instance 1 is object 21, instance 2 object 16.
    """
    names = {16: "camera_synth16", 21: "laptop_synth21"}
    classes = {16: 3, 21: 5}
    order = (21, 16)  # instance id i + 1 <-> gt_RTs row i
    scales = {16: 0.3, 21: 0.45}
    for sub in ("split/real_test", "gts/real_test", "obj_models/real_test"):
        (root / sub).mkdir(parents=True)
    info = {}
    for obj_id, name in names.items():
        pts = _vertices(heldout, obj_id)
        np.savetxt(root / "obj_models/real_test" / f"{name}_vertices.txt", pts)
        ext = pts[np.concatenate([pts.argmin(0), pts.argmax(0)])]  # Oryon: 6 extreme vertices
        info[name] = {
            "diameter": 1000 * float(np.linalg.norm(ext[:, None] - ext[None], axis=-1).max())
        }
        _write_obj(root / "obj_models/real_test" / f"{name}.obj", heldout.object_model(obj_id))
    (root / "obj_models/real_test/models_info.json").write_text(json.dumps(info))
    rng = np.random.default_rng(7)
    base = {o: random_rotation(rng) for o in order}
    meshes = [heldout.object_model(o) for o in order]
    for scene in (1, 2):
        folder = root / "split/real_test" / f"scene_{scene}"
        folder.mkdir()
        for image in (0, 1):
            poses = []
            for o, x in zip(order, (0.14, -0.14), strict=True):
                pose = np.eye(4)
                pose[:3, :3] = _small_rotation(rng, 8.0) @ base[o]
                pose[:3, 3] = [x, rng.uniform(-0.03, 0.03), rng.uniform(0.55, 0.65)]
                poses.append(pose)
            out = heldout.renderer.render(meshes, poses, REAL275_K, 640, 480)
            stem = folder / f"{image:04d}"
            ids = np.where(out.instance >= 0, out.instance + 1, 255).astype(np.uint8)
            depth_mm = np.round(np.asarray(out.depth, np.float64) * 1000.0).astype(np.uint16)
            cv2.imwrite(f"{stem}_color.png", out.rgb[:, :, ::-1])
            cv2.imwrite(f"{stem}_depth.png", depth_mm)
            cv2.imwrite(f"{stem}_mask.png", ids)
            Path(f"{stem}_meta.txt").write_text(
                "".join(f"{i + 1} {classes[o]} {names[o]}\n" for i, o in enumerate(order))
            )
            scaled = []
            for o, pose in zip(order, poses, strict=True):
                sr = pose.copy()
                sr[:3, :3] *= scales[o]
                scaled.append(sr)
            gt = {"gt_RTs": np.stack(scaled), "gt_class_ids": np.array([classes[o] for o in order])}
            pkl = root / "gts/real_test" / f"results_real_test_scene_{scene}_{image:04d}.pkl"
            pkl.write_bytes(pickle.dumps(gt))
    lines = []
    for o in (16, 21):
        lines.append(f"real_test, 1 0, 2 1, {classes[o]} {names[o]}")
        lines.append(f"real_test, 2 0, 1 1, {classes[o]} {names[o]}")
    pair_dir = root / "fixed_split" / "cross_scene_test"
    pair_dir.mkdir(parents=True)
    (pair_dir / "instance_list.txt").write_text("\n".join(lines) + "\n")
    return lines


def renumber_images(scene_dir: Path, new_ids: dict[int, int]) -> None:
    """Rename the BOP frames of `scene_dir` (JSON keys and image files) old id -> new id."""
    for name in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json"):
        path = scene_dir / name
        data = json.loads(path.read_text())
        path.write_text(json.dumps({str(new_ids[int(k)]): v for k, v in data.items()}))
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        for path in sorted((scene_dir / sub).iterdir(), reverse=True):
            old, rest = path.name[:6], path.name[6:]
            path.rename(path.with_name(f"{new_ids[int(old)]:06d}{rest}"))


def tyol_pairs(split: Path) -> list[tuple[int, int, int, int]]:
    """(scene, reference frame, query frame, obj) of the Oryon TYO-L sampler's rule: same
    scene and object, query id >= reference id + 10 (docs/evaluation.md §7.4)."""
    out = []
    for scene_dir in sorted(split.iterdir()):
        gts = json.loads((scene_dir / "scene_gt.json").read_text())
        frames = [(int(im), gt["obj_id"]) for im, items in gts.items() for gt in items]
        for ref, obj in frames:
            out.extend(
                (int(scene_dir.name), ref, query, obj)
                for query, q_obj in frames
                if q_obj == obj and query >= ref + 10
            )
    return out


# ------------------------------------------------------------------------------- checks
DEG_PER_PIXEL = 0.004


def rotated_oracle(variables, batch):
    """The GT query ROC turned about the ROC box centre (z axis) by DEG_PER_PIXEL x the query's
    mask pixels: a predictor whose pose error is a known rotation, different for every pair."""
    del variables
    roc = jnp.asarray(batch["query_roc"], jnp.float32) - 0.5
    pixels = jnp.asarray(batch["query_mask"]).sum(axis=(1, 2)).astype(jnp.float32)
    angle = jnp.radians(DEG_PER_PIXEL * pixels)[:, None, None]
    x, y = roc[..., 0], roc[..., 1]
    turned = [jnp.cos(angle) * x - jnp.sin(angle) * y, jnp.sin(angle) * x + jnp.cos(angle) * y]
    return jnp.stack(turned + [roc[..., 2]], axis=-1) + 0.5


def _write_obj(path: Path, mesh) -> None:
    """The NOCS-style OBJ of `mesh` (metres): `v` lines, then `f` lines with 1-based `i/t/n`
    references (texture and normal indices are read past)."""
    lines = [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in np.asarray(mesh.vertices, np.float64)]
    lines += [f"f {a + 1}/1/1 {b + 1}/1/1 {c + 1}/1/1" for a, b, c in np.asarray(mesh.faces)]
    path.write_text("# test model\n" + "\n".join(lines) + "\n")


def _vertices(heldout: SyntheticPairSource, obj_id: int) -> np.ndarray:
    return np.asarray(heldout.object_model(obj_id).vertices, np.float64)


def _run(experiment, dataset: str, root: Path, out: Path, predictor=oracle_predictor) -> dict:
    request = EvalRequest(
        dataset=dataset,
        data_root=str(root),
        workdir=str(out),
        batch_size=2,
        progress=False,
        num_overlays=2,
    )
    return evaluate(request, config=experiment, predictor=predictor)


def _read_outputs(out: Path, summary: dict) -> tuple[list[dict], dict[str, dict], str]:
    """(per-pair results, summary table rows by label, report.md) after checking the files."""
    for name in EXPECTED_FILES:
        assert (out / name).is_file(), name
    data = json.loads((out / reports.RESULTS_JSON).read_text())
    pairs = data["pairs"]
    overlays = list((out / reports.OVERLAY_DIR).glob("*.png"))
    assert len(overlays) == min(2, len(pairs))
    assert data["summary"]["num_pairs"] == summary["num_pairs"] == len(pairs)
    assert data["summary"]["num_invalid"] == 0 and data["summary"]["num_failed"] == 0
    with open(out / reports.bop_csv_name(get_protocol(summary["dataset"]))) as f:
        rows = list(csv.DictReader(f))
    assert [(int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"])) for r in rows] == [
        (p["scene_id"], p["im_id"], p["obj_id"]) for p in pairs
    ]
    table = data["summary"]["table"]
    by_label = {r["label"]: r for r in table["rows"] + table["summary"]}
    return pairs, by_label, (out / reports.REPORT_MD).read_text()


def small_angle_deg(pred, gt) -> float:
    """Rotation angle between `pred` (projected onto SO(3)) and `gt`, well conditioned near 0:
    2 arcsin(||R1 - R2||_F / sqrt(8))."""
    u, _, vt = np.linalg.svd(np.asarray(pred, np.float64)[:3, :3])
    r1, r2 = u @ vt, np.asarray(gt, np.float64)[:3, :3]
    return float(np.degrees(2.0 * np.arcsin(min(1.0, np.linalg.norm(r1 - r2) / np.sqrt(8.0)))))


def _check_pose_errors(pairs: list[dict], points: dict[int, np.ndarray], *, rotated: bool):
    """ADD / ADD-S / rotation of every pair recomputed from its poses in float64; the rotation
    is the injected one (`rotated_oracle`) or ~0 (the oracle: ADD-0.1d correct, < 0.5 deg)."""
    for p in pairs:
        assert p["valid"]
        pts = points[p["obj_id"]]
        assert p["add_m"] == pytest.approx(add_ref(p["pred_pose"], p["gt_pose"], pts), abs=1e-7)
        assert p["adds_m"] == pytest.approx(adds_ref(p["pred_pose"], p["gt_pose"], pts), abs=1e-7)
        rot = small_angle_deg(p["pred_pose"], p["gt_pose"])
        # arccos of the trace (the definition) resolves ~0.03 deg near 0 for float32 rotations
        assert p["rot_deg"] == pytest.approx(rot, abs=0.05)
        if rotated:
            assert rot == pytest.approx(DEG_PER_PIXEL * p["num_points"], abs=0.1)
        else:
            assert rot < 0.5 and p["add_01d_correct"] == 1
            assert p["add_m"] < 0.01 * p["diameter_m"]


def _per_object(pairs: list[dict]) -> dict[int, list[dict]]:
    groups: dict[int, list[dict]] = {}
    for p in pairs:
        groups.setdefault(p["obj_id"], []).append(p)
    return groups


def _check_auc_table(pairs, by_label, protocol) -> dict[str, dict[str, float]]:
    """Per-object VOCap AUCs, group rows (mean of members), mean and pooled rows; returns the
    recomputed {row label: {column: value}}."""
    columns = {"ADD-S AUC": "adds_m", "ADD AUC": "add_m"}
    ours: dict[str, dict[str, float]] = {}
    per_obj = _per_object(pairs)
    for obj_id, group in per_obj.items():
        label = protocol.object_name(obj_id)
        ours[label] = {c: vocap_ref([p[f] for p in group]) for c, f in columns.items()}
        assert by_label[label]["count"] == len(group)
    for name, members in YCBV_GROUPS.items():
        if set(members) <= set(per_obj):
            names = [protocol.object_name(m) for m in members]
            ours[name] = {c: float(np.mean([ours[n][c] for n in names])) for c in columns}
    object_labels = [protocol.object_name(o) for o in per_obj]
    ours["mean"] = {c: float(np.mean([ours[n][c] for n in object_labels])) for c in columns}
    ours["pooled"] = {c: vocap_ref([p[f] for p in pairs]) for c, f in columns.items()}
    assert set(ours) == set(by_label)
    for label, values in ours.items():
        for column, value in values.items():
            assert by_label[label]["values"][column] == pytest.approx(value, abs=1e-12)
    return ours


def _paper_row(report: str, label: str) -> str:
    return next(line for line in report.splitlines() if line.startswith(f"| {label} |"))


def _check_ar(pairs, by_label, *, points, diameters, K_of, width: int, vsd: bool) -> None:
    """Per-pair MSSD / MSPD recomputed from the poses (objects without symmetries), the
    per-pair AR parts from the errors, and the AR / ADD(S)-0.1d table entries."""
    for p in pairs:
        pts, d_mm = points[p["obj_id"]], 1000.0 * diameters[p["obj_id"]]
        est, gt = transform(p["pred_pose"], pts), transform(p["gt_pose"], pts)
        mssd = 1000.0 * np.linalg.norm(est - gt, axis=1).max()
        assert p["mssd_mm"] == pytest.approx(mssd, abs=1e-3)
        K = K_of(p)
        px_est, px_gt = ((x @ K.T)[:, :2] / x[:, 2:] for x in (est, gt))
        mspd = np.linalg.norm(px_est - px_gt, axis=1).max()
        assert p["mspd_px"] == pytest.approx(mspd, abs=1e-3)
        parts = [
            np.mean(p["mssd_mm"] < THETAS * d_mm),
            np.mean(p["mspd_px"] < MSPD_PX * width / 640),
        ]
        assert p["ar_mssd"] == pytest.approx(parts[0]) and p["ar_mspd"] == pytest.approx(parts[1])
        assert (p["vsd"] is not None) == vsd
        if vsd:
            errors = np.asarray(p["vsd"], np.float64)
            assert errors.shape == (10,)
            parts.append(np.mean(errors[:, None] < THETAS[None, :]))
            assert p["ar_vsd"] == pytest.approx(parts[2])
        assert p["ar"] == pytest.approx(np.mean(parts))
    per_obj = _per_object(pairs)
    columns = {"AR": "ar", "AR_MSSD": "ar_mssd", "AR_MSPD": "ar_mspd"}
    if vsd:
        columns["AR_VSD"] = "ar_vsd"
    mean = by_label["mean"]["values"]
    assert ("AR_VSD" in mean) == vsd
    for column, field in columns.items():
        expected = np.mean([np.mean([p[field] for p in g]) for g in per_obj.values()])
        assert mean[column] == pytest.approx(expected, abs=1e-12)
        # the paper's mean for Real275 / TYO-L: over all pairs
        pooled = by_label["pooled"]["values"][column]
        assert pooled == pytest.approx(np.mean([p[field] for p in pairs]), abs=1e-12)
    recall = [
        np.mean([add_ref(p["pred_pose"], p["gt_pose"], points[o]) <= 0.1 * diameters[o] for p in g])
        for o, g in per_obj.items()
    ]
    assert mean["ADD(S)-0.1d"] == pytest.approx(np.mean(recall), abs=1e-12)


def _check_report_ar_row(report: str, by_label: dict, paper: tuple[float, float]) -> None:
    mean = by_label["pooled"]["values"]  # the paper's mean is over its pairs
    label = "o2a-jax (this run, default metrics)"  # these protocol tests run the default mode
    ours = f"| {label} | {100 * mean['AR']:.1f} | {100 * mean['ADD(S)-0.1d']:.1f} |"
    assert ours in report.splitlines()
    assert "not a like-for-like comparison" in report
    assert f"| One2Any (paper) | {paper[0]:.1f} | {paper[1]:.1f} |" in report.splitlines()


def _selection(pairs, *keys) -> list[tuple]:
    return [tuple(p[k] for k in keys) for p in pairs]


# -------------------------------------------------------------------------------- tests
def test_ycbv_first_annotated_frame_is_the_reference_and_auc_tables_recompute(
    experiment, heldout, ycbv_root, tmp_path
):
    protocol = get_protocol("ycbv")
    points = {o: _vertices(heldout, o) for o in OBJECTS}
    summary = _run(experiment, "ycbv", ycbv_root, tmp_path / "oracle")
    pairs, by_label, _ = _read_outputs(tmp_path / "oracle", summary)
    expected = first_frame_pairs(ycbv_root / "test")
    keys = ("scene_id", "ref_im_id", "im_id", "obj_id")
    assert sorted(_selection(pairs, *keys)) == sorted(expected)
    assert all(p["ref_scene_id"] == p["scene_id"] for p in pairs)
    assert (1, 1, 1, pairs[2]["obj_id"]) == _selection(pairs, *keys)[2]  # scene 1: frame 1
    assert sum(p["ref_im_id"] == p["im_id"] for p in pairs) == 4  # one reference per video
    assert {p["obj_id"] for p in pairs} == set(OBJECTS) and len(pairs) == 7
    assert all(p["sequence"] == "" for p in pairs)
    _check_pose_errors(pairs, points, rotated=False)
    assert by_label["pooled"]["values"]["ADD AUC"] > 0.99

    summary = _run(experiment, "ycbv", ycbv_root, tmp_path / "rotated", rotated_oracle)
    pairs, by_label, report = _read_outputs(tmp_path / "rotated", summary)
    assert sorted(_selection(pairs, *keys)) == sorted(expected)
    _check_pose_errors(pairs, points, rotated=True)
    ours = _check_auc_table(pairs, by_label, protocol)
    assert "blocks" in ours and 0.5 < ours["pooled"]["ADD AUC"] < 0.99
    for label, src, paper in (("blocks", "blocks", (94.1, 80.9)), ("mean", "pooled", (93.7, 84.4))):
        adds, add = 100 * ours[src]["ADD-S AUC"], 100 * ours[src]["ADD AUC"]
        expected_row = f"| {label} | {adds:.1f} | {paper[0]:.1f} | {add:.1f} | {paper[1]:.1f} |"
        assert _paper_row(report, label) == expected_row
    assert _paper_row(report, "can") == "| can | – | 94.4 | – | 84.9 |"  # no can evaluated


@pytest.fixture
def encoded_references(monkeypatch):
    """Every reference condition One2Any encodes at run time: (batch size, fingerprint)."""
    seen: list[tuple[int, float]] = []
    original = One2Any.encode_reference

    def counting(self, ref_cond, *, train=False):
        jax.debug.callback(lambda c: seen.append((c.shape[0], float(np.sum(c)))), ref_cond)
        return original(self, ref_cond, train=train)

    monkeypatch.setattr(One2Any, "encode_reference", counting)
    jax.clear_caches()  # no trace made without the counter is reused
    yield seen
    monkeypatch.undo()
    jax.clear_caches()  # and none made with it outlives the test


def test_ycbv_tracking_holds_the_first_frame_and_encodes_it_once_per_sequence(
    experiment, heldout, ycbv_root, tmp_path, encoded_references
):
    protocol = get_protocol("ycbv_tracking")
    summary = _run(experiment, "ycbv_tracking", ycbv_root, tmp_path / "oracle")
    pairs, by_label, _ = _read_outputs(tmp_path / "oracle", summary)
    expected = first_frame_pairs(ycbv_root / "test")
    keys = ("scene_id", "ref_im_id", "im_id", "obj_id")
    assert sorted(_selection(pairs, *keys)) == sorted(expected)
    sequences: dict[str, set] = {}
    for p in pairs:
        sequences.setdefault(p["sequence"], set()).add((p["scene_id"], p["obj_id"], p["ref_im_id"]))
    videos = {(scene, obj, ref) for scene, ref, _, obj in expected}
    assert len(sequences) == len(videos) == 4 and all(len(v) == 1 for v in sequences.values())
    assert set().union(*sequences.values()) == videos
    _check_pose_errors(pairs, {o: _vertices(heldout, o) for o in OBJECTS}, rotated=False)

    # The model path (random tiny weights), one frame per batch: a video of 2 frames spans 2
    # batches, and its reference must still be encoded once.
    ckpt = write_random_checkpoint(tmp_path / "ckpt", experiment.model)
    request = EvalRequest(
        dataset="ycbv_tracking",
        checkpoint=str(ckpt),
        data_root=str(ycbv_root),
        workdir=str(tmp_path / "model"),
        batch_size=1,
        progress=False,
        num_overlays=2,
    )
    model_summary = evaluate(request, config=experiment)
    assert [n for n, _ in encoded_references] == [1] * 4
    assert len({round(f, 2) for _, f in encoded_references}) == 4  # four different references
    pairs, by_label, report = _read_outputs(tmp_path / "model", model_summary)
    assert sorted(_selection(pairs, *keys)) == sorted(expected) and len(pairs) == 7
    ours = _check_auc_table(pairs, by_label, protocol)
    adds, add = 100 * ours["pooled"]["ADD-S AUC"], 100 * ours["pooled"]["ADD AUC"]
    assert _paper_row(report, "mean") == f"| mean | {adds:.1f} | 93.8 | {add:.1f} | 84.8 |"


@pytest.mark.parametrize("batch_size", [1, 3])
def test_tracking_runner_gives_every_batch_the_inputs_of_its_own_sequence(
    experiment, ycbv_root, batch_size
):
    # run_pairs with a recording stand-in step: `sequence_inputs` runs once per video, on its
    # first frame, and each batch carries the inputs of the video its frames belong to.
    protocol = get_protocol("ycbv_tracking")
    settings = protocol.record_settings(crop_size=experiment.data.crop_size)
    source, _ = open_dataset_source(protocol, ycbv_root, settings=settings)
    encoded, batches = [], []

    def sequence_inputs(pair):
        encoded.append((pair.meta.scene_id, pair.meta.im_id))
        return {"ref_tokens": np.array([pair.meta.scene_id, pair.meta.ref_im_id])}

    def step(variables, batch, key):
        batches.append((batch["ref_tokens"], batch["ref_pose"]))
        return reference_pose_outputs(batch)

    session = InferenceSession(step, batch_size=batch_size)
    run = run_pairs(source, session, progress=False, sequence_inputs=sequence_inputs)
    expected = first_frame_pairs(ycbv_root / "test")
    firsts = sorted({(scene, ref) for scene, ref, _, _ in expected})
    assert sorted(encoded) == firsts  # once per video, on its reference frame
    gt_pose = {}
    for scene_dir in (ycbv_root / "test").iterdir():
        for im, items in json.loads((scene_dir / "scene_gt.json").read_text()).items():
            for gt in items:
                pose = np.eye(4)
                pose[:3, :3] = np.reshape(gt["cam_R_m2c"], (3, 3))
                pose[:3, 3] = np.asarray(gt["cam_t_m2c"]) / 1000.0
                gt_pose[(int(scene_dir.name), int(im))] = pose
    for tokens, ref_pose in batches:
        for row in ref_pose:  # every frame's reference is the video's, whose inputs it gets
            assert np.allclose(row, gt_pose[tuple(int(v) for v in tokens)], atol=1e-5)
    assert len(run.outcomes) == len(expected)
    if batch_size == 1:
        # a 2-frame video spans 2 batches; one more call: the warm-up of the first batch
        assert len(batches) == len(expected) + 1


def test_real275_pair_list_is_evaluated_cross_scene_with_ar_and_add_recomputed(
    experiment, heldout, tmp_path
):
    lines = write_real275(heldout, tmp_path / "real275")
    obj_ids = {"camera_synth16": 1, "laptop_synth21": 2}  # 1-based in sorted model names
    listed = []
    for line in lines:
        _, ref, query, obj = (part.strip() for part in line.split(","))
        listed.append((*map(int, ref.split()), *map(int, query.split()), obj_ids[obj.split()[1]]))
    points = {i: _vertices(heldout, s) for i, s in ((1, 16), (2, 21))}
    diameters = {}
    for i, pts in points.items():
        ext = pts[np.concatenate([pts.argmin(0), pts.argmax(0)])]  # Oryon: 6 extreme vertices
        diameters[i] = float(np.linalg.norm(ext[:, None] - ext[None], axis=-1).max())
    keys = ("ref_scene_id", "ref_im_id", "scene_id", "im_id", "obj_id")

    summary = _run(experiment, "real275", tmp_path / "real275", tmp_path / "oracle")
    pairs, by_label, _ = _read_outputs(tmp_path / "oracle", summary)
    assert _selection(pairs, *keys) == listed
    assert all(p["ref_scene_id"] != p["scene_id"] for p in pairs)  # cross-scene split
    for p in pairs:
        assert p["diameter_m"] == pytest.approx(diameters[p["obj_id"]], rel=1e-6)
        assert np.linalg.det(np.asarray(p["gt_pose"])[:3, :3]) == pytest.approx(1.0, abs=1e-6)
    _check_pose_errors(pairs, points, rotated=False)
    assert by_label["mean"]["values"]["ADD(S)-0.1d"] == 1.0

    out = tmp_path / "rotated"
    summary = _run(experiment, "real275", tmp_path / "real275", out, rotated_oracle)
    pairs, by_label, report = _read_outputs(out, summary)
    assert _selection(pairs, *keys) == listed
    _check_pose_errors(pairs, points, rotated=True)
    _check_ar(
        pairs, by_label, points=points, diameters=diameters, K_of=lambda p: REAL275_K, width=640,
        vsd=True,
    )  # fmt: skip
    mean = by_label["mean"]["values"]
    assert 0.0 < mean["AR"] < 1.0
    degree_cm = [c for c in mean if re.fullmatch(r"\d+°\d+ cm", c)]
    assert len(degree_cm) == 4
    for column in degree_cm:
        n, m = map(float, re.findall(r"\d+", column))
        hits = [
            [p["rot_deg"] <= n and p["trans_cm"] <= m for p in g]
            for g in _per_object(pairs).values()
        ]
        assert mean[column] == pytest.approx(np.mean([np.mean(h) for h in hits]), abs=1e-12)
    _check_report_ar_row(report, by_label, (54.9, 41.0))


def test_tyol_same_scene_pair_list_with_vsd_in_the_ar_recomputed(experiment, heldout, tmp_path):
    root = tmp_path / "tyol"
    split = write_bop_dataset(heldout, root, 3, 2, split_dir="test", depth_scale=0.1)
    for scene_dir in sorted(split.iterdir()):
        renumber_images(scene_dir, {0: 2, 1: 12})
    expected = tyol_pairs(split)
    assert [(a, q) for _, a, q, _ in expected] == [(2, 12)] * 3  # 12 >= 2 + 10; not (12, 2)
    pair_dir = root / "fixed_split" / "test"
    pair_dir.mkdir(parents=True)
    (pair_dir / "instance_list.txt").write_text(
        "".join(f"test, {s} {a}, {s} {q}, {o}\n" for s, a, q, o in expected)
    )
    keys = ("scene_id", "ref_im_id", "im_id", "obj_id")
    summary = _run(experiment, "tyol", root, tmp_path / "oracle")
    pairs, by_label, _ = _read_outputs(tmp_path / "oracle", summary)
    assert _selection(pairs, *keys) == expected
    assert all(p["ref_scene_id"] == p["scene_id"] for p in pairs)
    points = {o: _vertices(heldout, o) for o in {p["obj_id"] for p in pairs}}
    _check_pose_errors(pairs, points, rotated=False)
    assert by_label["mean"]["values"]["ADD(S)-0.1d"] == 1.0

    summary = _run(experiment, "tyol", root, tmp_path / "rotated", rotated_oracle)
    pairs, by_label, report = _read_outputs(tmp_path / "rotated", summary)
    assert _selection(pairs, *keys) == expected
    _check_pose_errors(pairs, points, rotated=True)
    diameters = {o: heldout.object_info(o).diameter_m for o in points}
    cams = {int(d.name): json.loads((d / "scene_camera.json").read_text()) for d in split.iterdir()}

    def reference_K(p):  # the official evaluator's K: the reference image's
        return np.asarray(cams[p["ref_scene_id"]][str(p["ref_im_id"])]["cam_K"]).reshape(3, 3)

    width = experiment.data.synthetic.image_size
    _check_ar(
        pairs, by_label, points=points, diameters=diameters, K_of=reference_K, width=width,
        vsd=True,
    )  # fmt: skip
    assert 0.0 < by_label["mean"]["values"]["AR"] < 1.0
    _check_report_ar_row(report, by_label, (42.0, 34.6))

    # VSD renders models/ in default mode, models_eval/ in official mode (the official evaluator)
    protocol = get_protocol("tyol")
    for o in points:
        ply = read_ply(root / "models_eval" / f"obj_{o:06d}.ply")
        write_ply(root / "models_eval" / f"obj_{o:06d}.ply", 2.0 * ply.vertices, ply.faces)
    kw = protocol.record_settings(crop_size=16)
    for mode, folder in (("default", "models"), ("official", "models_eval")):
        _, models = open_dataset_source(protocol, root, settings=kw, metrics_mode=mode)
        for o, model in models.items():
            want = read_ply(root / folder / f"obj_{o:06d}.ply").vertices / 1000.0
            np.testing.assert_allclose(model.mesh.vertices, want, rtol=1e-6, err_msg=mode)


def test_an_ar_without_vsd_is_labelled_in_the_table_the_paper_layout_and_the_summary():
    """Real275 / TYO-L rows whose VSD could not be computed (no mesh): the table carries the
    note, the paper-layout header says "AR without VSD", the summary flags it; with VSD none."""
    from o2a_jax.eval import scoring

    protocol = get_protocol("real275")
    base = {"obj_id": 1, "scored": True, "valid": True, "time_s": 0.1, "failure": None}
    rows = [
        dict(base, add_01d_correct=1, ar=0.5, ar_mssd=0.6, ar_mspd=0.4, ar_vsd=None,
             **{k: 1 for k in ("5deg5cm", "10deg5cm", "15deg5cm", "10deg10cm")}),
        dict(base, add_01d_correct=0, ar=0.3, ar_mssd=0.2, ar_mspd=0.4, ar_vsd=None,
             **{k: 0 for k in ("5deg5cm", "10deg5cm", "15deg5cm", "10deg10cm")}),
    ]  # fmt: skip
    table = scoring.summary_table(rows, protocol, "default")
    assert scoring.AR_WITHOUT_VSD_NOTE in table.notes
    assert scoring.AR_WITHOUT_VSD_NOTE in table.to_markdown()
    layout = reports.paper_layout_markdown(table, protocol)
    assert "| method | AR without VSD | ADD-0.1d |" in layout
    assert table.row("pooled").values[0] == pytest.approx(0.4)  # AR over the two pairs
    summary = scoring.summarize(rows, protocol, "default", unscorable="failure")
    assert summary["ar_without_vsd"] is True
    with_vsd = [dict(r, ar_vsd=0.5) for r in rows]
    table = scoring.summary_table(with_vsd, protocol, "default")
    assert scoring.AR_WITHOUT_VSD_NOTE not in table.notes
    assert "| method | AR | ADD-0.1d |" in reports.paper_layout_markdown(table, protocol)
