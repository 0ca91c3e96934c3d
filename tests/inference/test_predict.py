"""Inference API and `python -m o2a_jax.inference.predict`: CLI = API on files, tracking = per-frame
estimation with the reference encoded once, oracle-exact poses, and bad input."""

from __future__ import annotations

import json

import cv2
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.metric_refs import rotation_deg_ref
from helpers.predict_inputs import DEPTH_SCALE, predict_argv, write_files

from o2a_jax.inference import predict
from o2a_jax.inference.estimator import Frame, PoseEstimator
from o2a_jax.inference.predictors import oracle_predictor


def _frame(view, depth=None, mask=None) -> Frame:
    return Frame(
        view.rgb,
        view.depth if depth is None else depth,
        view.mask if mask is None else mask,
        view.K,
    )


def test_predict_cli_on_image_files_gives_the_api_pose(tmp_path, views, checkpoint):
    _, ref, query, _ = views
    files = write_files(tmp_path, ref, query)
    doc = predict.run(predict_argv(files, tmp_path / "out", checkpoint))
    assert (tmp_path / "out" / "pose.png").is_file()
    saved = json.loads((tmp_path / "out" / "pose.json").read_text())
    assert saved["rel_pose"] == doc["rel_pose"]

    # the API on the same inputs: depth PNG decoded by hand (value x depth scale = mm)
    png = cv2.imread(str(files["ref_depth"]), cv2.IMREAD_UNCHANGED)
    ref_depth = (png.astype(np.float64) * DEPTH_SCALE / 1000.0).astype(np.float32)
    estimator = PoseEstimator.from_checkpoint(checkpoint, crop_size=64)
    [result] = estimator.estimate(
        _frame(ref, depth=ref_depth), _frame(query), ref_pose=np.asarray(ref.pose)
    )
    assert np.allclose(result.rel_pose, doc["rel_pose"], atol=1e-5)
    assert np.allclose(result.pose, doc["pose"], atol=1e-5)
    assert result.pose == pytest.approx(result.rel_pose @ np.asarray(ref.pose))
    assert doc["confidence"] == pytest.approx(result.confidence)


class FakeTokensModel(nn.Module):
    """A small stand-in with One2Any's tracking interface (encode / predict_from_tokens)."""

    def setup(self) -> None:
        self.ref = nn.Conv(4, (3, 3))
        self.query = nn.Conv(3, (3, 3))

    def encode_reference(self, ref_cond):
        return jnp.mean(self.ref(ref_cond), axis=(1, 2))[:, None, :]

    def predict_from_tokens(self, query_rgb, tokens, *, train):
        bias = jnp.mean(tokens, axis=(1, 2))[:, None, None, None]
        return {"pred_nocs": nn.sigmoid(self.query(2.0 * query_rgb - 1.0) + bias)}

    def __call__(self, query_rgb, ref_cond, *, train):
        return self.predict_from_tokens(query_rgb, self.encode_reference(ref_cond), train=train)


def test_tracking_encodes_the_reference_once_and_matches_per_frame_estimates(views):
    _, ref, query, other = views
    model = FakeTokensModel()
    variables = model.init(
        jax.random.key(0), jnp.zeros((1, 64, 64, 3)), jnp.zeros((1, 64, 64, 7)), train=False
    )
    estimator = PoseEstimator(model, variables, crop_size=64, batch_size=1)
    calls = []
    encode = estimator.session.encode_reference
    estimator.session.encode_reference = lambda record: calls.append(1) or encode(record)
    frames = [_frame(query), _frame(other.query.view), _frame(query)]
    tracked = list(estimator.track(_frame(ref), frames, chunk=1))
    assert len(calls) == 1 and len(tracked) == 3
    direct = estimator.estimate(_frame(ref), frames)
    for a, b in zip(tracked, direct, strict=True):
        assert np.allclose(a.roc, b.roc, atol=1e-5)
        assert a.valid == b.valid and a.num_points == b.num_points


def test_missing_input_file_is_a_clear_cli_error(tmp_path, views, checkpoint, capsys):
    _, ref, query, _ = views
    files = write_files(tmp_path, ref, query)
    files["query_rgb"] = tmp_path / "nope.png"
    assert predict.main(predict_argv(files, tmp_path / "out", checkpoint)) == 2
    assert f"--query-rgb: file {tmp_path / 'nope.png'} does not exist" in capsys.readouterr().err


def test_depth_rgb_size_mismatch_and_tiny_mask_are_clear_errors(views, checkpoint):
    _, ref, query, _ = views
    estimator = PoseEstimator.from_checkpoint(checkpoint, crop_size=64)
    with pytest.raises(
        ValueError,
        match=r"queries\[0\]\.depth: shape \(64, 128\) does not "
        r"match the RGB image \(128, 128\)",
    ):
        estimator.estimate(_frame(ref), _frame(query, depth=query.depth[::2]))
    mask = np.zeros_like(query.mask)
    ys, xs = np.nonzero(query.mask)
    mask[ys[:10], xs[:10]] = True
    with pytest.raises(ValueError, match=r"queries\[0\]: cannot be used .*10 < 50"):
        estimator.estimate(_frame(ref), _frame(query, mask=mask))
    with pytest.raises(ValueError, match=r"reference\.mask: expected a bool mask"):
        estimator.estimate(_frame(ref, mask=ref.mask.astype(np.uint8)), _frame(query))


def test_oracle_estimator_recovers_the_relative_pose(views):
    """The API's crop + solver path with the model replaced by the GT ROC (query_poses)."""
    _, ref, query, _ = views
    estimator = PoseEstimator(FakeTokensModel(), None, crop_size=64, predictor=oracle_predictor)
    [result] = estimator.estimate(
        _frame(ref), _frame(query), ref_pose=ref.pose, query_poses=[query.pose]
    )
    assert result.valid and result.confidence > 0.9
    assert rotation_deg_ref(result.pose, query.pose) < 0.5
    assert np.linalg.norm(result.pose[:3, 3] - np.asarray(query.pose)[:3, 3]) < 2e-3
