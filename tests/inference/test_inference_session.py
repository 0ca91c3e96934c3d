"""The batched inference session (`inference.session`) that PoseEstimator and eval share.

Protects: a partial batch is padded with copies of its last record ("fixed": to batch_size,
"power_of_two": to the next power of two) and only the real rows come back, in order, poses in
float64; the step sees the nine device fields only; batch k runs with `fold_in(key(seed), k)`;
reference inputs switch to the reference step; with the GT ROC a padded batch gives the poses of
the unpadded one and of the records (float64 numpy check); the solver's `min_points` applies.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from o2a_jax.data.record_settings import RecordSettings
from o2a_jax.data.synthetic.config import SyntheticConfig
from o2a_jax.data.synthetic.generator import SyntheticPairSource
from o2a_jax.inference.predictors import oracle_predictor
from o2a_jax.inference.session import DEVICE_FIELDS, InferenceSession
from o2a_jax.inference.solver import SolverSettings

CONFIG = SyntheticConfig(
    seed=3, num_objects=8, image_size=96, max_triangles=600, num_pairs=4, num_heldout_pairs=2
)


@pytest.fixture(scope="module")
def records():
    source = SyntheticPairSource(CONFIG, settings=RecordSettings(crop_size=32, roc_rule="clip"))
    return [source[i] for i in (0, 1, 3)]  # their GT ROC is inside the cube (pair 2 is clipped)


class RecordingStep:
    """A stand-in step: records each call's batch and key; row i's outputs are numbers of the
    batch's row i (its ref_pose as float32 poses, its query_roc as the ROC)."""

    def __init__(self) -> None:
        self.calls: list[tuple[dict, jax.Array]] = []

    def __call__(self, variables, batch, key):
        self.calls.append((dict(batch), key))
        b = batch["ref_pose"].shape[0]
        return {
            "pred_roc": batch["query_roc"],
            "pred_rel_pose": batch["ref_pose"] * 2.0,
            "pred_pose": batch["ref_pose"],
            "inlier_ratio": np.arange(b, dtype=np.float32),
            "num_points": np.arange(b, dtype=np.int32),
            "valid": np.ones(b, bool),
        }


@pytest.mark.parametrize(
    ("padding", "batch_size", "n", "rows"),
    [("fixed", 4, 3, 4), ("fixed", 4, 1, 4), ("power_of_two", 8, 3, 4),
     ("power_of_two", 8, 1, 1), ("power_of_two", 6, 5, 6), ("power_of_two", 4, 4, 4)],
)  # fmt: skip
def test_a_partial_batch_is_padded_with_its_last_record_and_the_padding_dropped(
    records, padding, batch_size, n, rows
):
    step = RecordingStep()
    session = InferenceSession(step, batch_size=batch_size, padding=padding)
    chunk = [records[i % len(records)] for i in range(n)]
    out = session.predict(chunk)
    [(batch, _)] = step.calls
    assert set(batch) == set(DEVICE_FIELDS)
    for name in DEVICE_FIELDS:
        assert batch[name].shape == (rows, *np.shape(records[0][name])), name
        for i in range(rows):  # the real rows in order, then copies of the last one
            np.testing.assert_array_equal(batch[name][i], chunk[min(i, n - 1)][name], name)
    assert {k: v.shape[0] for k, v in out.items()} == dict.fromkeys(out, n)
    assert out["pred_rel_pose"].dtype == np.float64 and out["pred_pose"].dtype == np.float64
    for i, record in enumerate(chunk):
        want = np.asarray(record["ref_pose"], np.float64)
        np.testing.assert_array_equal(out["pred_pose"][i], want)
        np.testing.assert_array_equal(out["pred_rel_pose"][i], 2.0 * want)
        np.testing.assert_array_equal(out["pred_roc"][i], record["query_roc"])
    np.testing.assert_array_equal(out["num_points"], np.arange(n))


def test_batch_k_of_a_session_uses_the_kth_folded_key_and_reference_inputs_pick_the_step(
    records,
):
    step, reference_step = RecordingStep(), RecordingStep()
    session = InferenceSession(step, reference_step=reference_step, batch_size=2, seed=7)
    session.predict(records[:2])
    session.predict(records[:1], {"ref_tokens": np.ones((1, 3, 5))})
    session.predict(records[1:3])
    assert len(step.calls) == 2 and len(reference_step.calls) == 1
    assert "ref_tokens" not in step.calls[0][0] and "ref_tokens" not in step.calls[1][0]
    np.testing.assert_array_equal(reference_step.calls[0][0]["ref_tokens"], np.ones((1, 3, 5)))
    keys = [step.calls[0][1], reference_step.calls[0][1], step.calls[1][1]]
    base = jax.random.key(7)
    for k, key in enumerate(keys):
        want = jax.random.key_data(jax.random.fold_in(base, k))
        np.testing.assert_array_equal(jax.random.key_data(key), want)
    assert session.batches == 3


def test_encode_reference_encodes_one_record_reference_condition(records):
    seen = []

    def encoder(variables, cond):
        seen.append((variables, np.asarray(cond)))
        return np.asarray(cond).mean(axis=(1, 2))[:, None, :]

    session = InferenceSession(RecordingStep(), {"w": 1}, encoder=encoder)
    tokens = session.encode_reference(records[0])["ref_tokens"]
    [(variables, cond)] = seen
    assert variables == {"w": 1} and cond.shape == (1, 32, 32, 7) and tokens.shape == (1, 1, 7)
    np.testing.assert_array_equal(cond[0, ..., :3], records[0]["ref_rgb"])
    np.testing.assert_array_equal(cond[0, ..., 3:6], records[0]["ref_roc"])
    np.testing.assert_array_equal(cond[0, ..., 6], records[0]["ref_mask"])
    with pytest.raises(ValueError, match="no reference encoder"):
        InferenceSession(RecordingStep()).encode_reference(records[0])


def test_bad_sizes_and_paddings_are_errors(records):
    with pytest.raises(ValueError, match="batch_size: expected >= 1, got 0"):
        InferenceSession(RecordingStep(), batch_size=0)
    with pytest.raises(ValueError, match="padding: expected one of"):
        InferenceSession(RecordingStep(), padding="none")
    session = InferenceSession(RecordingStep(), batch_size=2)
    with pytest.raises(ValueError, match="expected 1 to 2 pair records, got 3"):
        session.predict(records)
    with pytest.raises(ValueError, match="expected 1 to 2 pair records, got 0"):
        session.predict([])
    with pytest.raises(ValueError, match="model: required unless a predictor is injected"):
        InferenceSession.for_model(None, None)


def test_oracle_poses_of_a_padded_batch_are_the_unpadded_and_the_record_poses(records):
    padded = InferenceSession.for_model(None, None, predictor=oracle_predictor, batch_size=4)
    unpadded = InferenceSession.for_model(None, None, predictor=oracle_predictor, batch_size=3)
    a, b = padded.predict(records), unpadded.predict(records)
    assert a["valid"].all() and b["valid"].all()
    np.testing.assert_allclose(a["pred_rel_pose"], b["pred_rel_pose"], atol=1e-5)
    for i, record in enumerate(records):
        rel = np.asarray(record["rel_pose"], np.float64)
        np.testing.assert_allclose(a["pred_rel_pose"][i], rel, atol=1e-4)
        want = rel @ np.asarray(record["ref_pose"], np.float64)
        np.testing.assert_allclose(a["pred_pose"][i], want, atol=1e-4)
        assert a["num_points"][i] == np.count_nonzero(record["query_mask"])


def test_the_solver_settings_min_points_makes_a_query_invalid(records):
    counts = [int(np.count_nonzero(r["query_mask"])) for r in records]
    solver = SolverSettings(min_points=min(counts) + 1)
    session = InferenceSession.for_model(
        None, None, predictor=oracle_predictor, solver=solver, batch_size=4
    )
    out = session.predict(records)
    np.testing.assert_array_equal(out["valid"], [c >= solver.min_points for c in counts])
    low = int(np.argmin(counts))
    np.testing.assert_array_equal(out["pred_rel_pose"][low], np.eye(4))
