"""The T-LESS protocol end to end (issue 17 item 4) on a BOP folder in `test_primesense`.

Protects: the split and the LINEMOD reference rule (per scene and object the first view is the
reference, and also a query), VSD on `models_cad/`, a T-LESS-style symmetric object (a
continuous symmetry about z through an offset plus a discrete flip, as objects 1-4: 126
transforms at the official step 0.05, more than the old capacity of 64) reaching the pair
records and the metrics: a prediction turned about the symmetry axis is correct under ADD-S /
MSSD / MSPD / VSD while its plain ADD error is large. Numbers are recomputed in float64 numpy
from the poses in results.json.
"""

from __future__ import annotations

import dataclasses
import json
import shutil

import jax.numpy as jnp
import numpy as np
import pytest
from helpers.eval_helpers import evaluate_folder, small_experiment
from helpers.metric_refs import add_ref, adds_ref

from o2a_jax.data.readers.ply import read_ply
from o2a_jax.data.synthetic.bop_export import write_bop_dataset
from o2a_jax.data.synthetic.generator import SyntheticPairSource
from o2a_jax.eval.protocols import get_protocol
from o2a_jax.eval.sources import open_dataset_source
from o2a_jax.geometry.symmetry import symmetry_transforms

OBJECT = 4  # a lathe (solid of revolution) whose axis is off the model origin
TURN_DEG = 90.0
FLIP_X = [1, 0, 0, 0, -1, 0, 0, 0, -1]  # 180 deg about x, as T-LESS objects 1-4


@pytest.fixture(scope="module")
def tless(tmp_path_factory):
    cfg = small_experiment(num_heldout_pairs=4)
    synthetic = dataclasses.replace(
        cfg.data.synthetic,
        num_objects=12,
        heldout_ids=(OBJECT,),
        symmetric_fraction=1.0,
        view_angle_min_deg=2.0,
        view_angle_max_deg=10.0,
        num_distractors=0,
        occluders=False,
    )
    source = SyntheticPairSource(synthetic, "heldout")
    info = source.object_info(OBJECT).models_info
    assert info["symmetries_continuous"][0]["axis"] == [0.0, 0.0, 1.0]
    root = tmp_path_factory.mktemp("tless")
    split = write_bop_dataset(source, root, 2, 2, split_dir="test_primesense", depth_scale=0.1)
    assert split.name == "test_primesense"
    shutil.copytree(root / "models", root / "models_cad")
    shutil.rmtree(root / "models")  # T-LESS has models_cad/ and models_eval/, no models/
    path = root / "models_eval" / "models_info.json"
    infos = json.loads(path.read_text())
    offset = np.asarray(infos[str(OBJECT)]["symmetries_continuous"][0]["offset"], np.float64)
    flip_t = (offset - np.reshape(FLIP_X, (3, 3)) @ offset).tolist()  # about an axis through it
    infos[str(OBJECT)]["symmetries_discrete"] = [
        [*FLIP_X[0:3], flip_t[0], *FLIP_X[3:6], flip_t[1], *FLIP_X[6:9], flip_t[2], 0, 0, 0, 1]
    ]
    path.write_text(json.dumps(infos))
    return root, source, offset / 1000.0, infos[str(OBJECT)]


def turned_about_the_axis(offset_m: np.ndarray):
    """A predictor: the GT query ROC of the object turned by TURN_DEG about its symmetry axis
    (model z through `offset_m`), i.e. the pose T_q P with P in the continuous symmetry."""
    angle = np.radians(TURN_DEG)
    c, s = np.cos(-angle), np.sin(-angle)
    turn = jnp.asarray([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], jnp.float32)
    centre = jnp.asarray(offset_m, jnp.float32)

    def predict(variables, batch):
        del variables
        roc = jnp.asarray(batch["query_roc"], jnp.float32)
        S = jnp.asarray(batch["roc_scale"], jnp.float32)
        pose = jnp.asarray(batch["ref_pose"], jnp.float32)
        scale, shift = S[:, 0, 0][:, None, None, None], S[:, None, None, :3, 3]
        ref_points = (roc - 0.5 - shift) / scale  # reference camera frame, m
        R, t = pose[:, None, None, :3, :3], pose[:, None, None, :3, 3]
        model = jnp.einsum("...ji,...j->...i", R, ref_points - t)  # model frame
        model = jnp.einsum("ij,...j->...i", turn, model - centre) + centre  # P^-1 m
        turned = jnp.einsum("...ij,...j->...i", R, model) + t
        return scale * turned + shift + 0.5

    return predict


def test_tless_protocol_reference_rule_records_and_symmetries(tless):
    root, _, _, info = tless
    protocol = get_protocol("tless")
    assert protocol.split == "test_primesense" and protocol.vsd_mesh_dir == "models_cad"
    settings = protocol.record_settings(crop_size=64)
    source, models = open_dataset_source(protocol, root, settings=settings)
    transforms, count = symmetry_transforms(info, max_sym_disc_step=0.05)
    assert count == 126  # 63 steps of the continuous symmetry x {identity, flip}
    metas = [source.meta(i) for i in range(len(source))]
    assert len(metas) == 4  # 2 scenes x 2 views, the reference view also a query
    assert sorted((m.scene_id, m.ref_im_id, m.im_id) for m in metas) == [
        (s, 0, q) for s in (0, 1) for q in (0, 1)
    ]
    record = source[1].record
    assert int(record["sym_count"]) == count
    np.testing.assert_allclose(record["sym_transforms"][:count], transforms[:count], atol=1e-6)
    assert models[OBJECT].mesh is not None and models[OBJECT].symmetric  # from models_cad/


def test_a_turn_about_the_symmetry_axis_is_correct_in_every_symmetric_metric(tless, tmp_path):
    root, source, offset_m, _ = tless
    summary, _ = evaluate_folder("tless", root, tmp_path / "oracle")
    assert summary["num_pairs"] == summary["num_scored"] == 4
    mean = next(r for r in summary["table"]["summary"] if r["label"] == "mean")["values"]
    assert mean["ADD(S)-0.1d"] == 1.0 and "AR_VSD" in mean and mean["AR"] > 0.9

    summary, saved = evaluate_folder(
        "tless", root, tmp_path / "turned", predictor=turned_about_the_axis(offset_m)
    )
    points = read_ply(root / "models_eval" / f"obj_{OBJECT:06d}.ply").vertices / 1000.0
    d = source.object_info(OBJECT).diameter_m
    for p in saved["pairs"]:
        pred, gt = np.asarray(p["pred_pose"]), np.asarray(p["gt_pose"])
        assert add_ref(pred, gt, points) > 0.1 * d  # far off as a rigid pose ...
        assert adds_ref(pred, gt, points) < 0.02 * d  # ... but on the symmetric surface
        assert p["add_01d_correct"] == 1 and p["symmetric"]
        assert p["mssd_mm"] < 0.05 * 1000.0 * d  # within the first MSSD threshold
        assert p["ar_mssd"] == 1.0 and p["ar_vsd"] > 0.8
    mean = next(r for r in summary["table"]["summary"] if r["label"] == "mean")["values"]
    assert mean["ADD(S)-0.1d"] == 1.0 and mean["AR"] > 0.8
