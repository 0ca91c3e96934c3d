"""The jitted pose step (`inference.pose_step`), the one place a predicted ROC map is clipped.

Protects: whatever a predictor returns, the step clips it to [0, 1] before mapping it back with
S^-1 (a predictor off the cube by up to 0.3 gives the same poses as its clipped self); with the
ground-truth ROC the relative pose is the record's (float64 numpy check of T_q = T_rel T_ref);
a query with fewer than `min_points` mask pixels is invalid, with the identity relative pose and
the reference pose as its prediction.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from o2a_jax.data.record import stack_records
from o2a_jax.data.record_settings import RecordSettings
from o2a_jax.data.synthetic.config import SyntheticConfig
from o2a_jax.data.synthetic.generator import SyntheticPairSource
from o2a_jax.inference.pose_step import make_pose_step
from o2a_jax.inference.predictors import oracle_predictor
from o2a_jax.inference.solver import make_solver

CONFIG = SyntheticConfig(
    seed=3, num_objects=8, image_size=96, max_triangles=600, num_pairs=4, num_heldout_pairs=2
)


@pytest.fixture(scope="module")
def batch():
    source = SyntheticPairSource(CONFIG, settings=RecordSettings(crop_size=32, roc_rule="clip"))
    return stack_records([source[0], source[1]])


def _off_cube(variables, batch):
    """The ground truth pushed out of the unit cube: -0.3 and +0.3 beyond it, alternately."""
    del variables
    roc = jnp.asarray(batch["query_roc"], jnp.float32)
    push = jnp.where(roc > 0.5, 0.3, -0.3)
    return roc + push * (jnp.arange(roc.shape[2]) % 2)[None, None, :, None]


def test_every_predictor_output_is_clipped_before_the_solve(batch):
    key = jax.random.key_data(jax.random.key(0))
    off = make_pose_step(_off_cube, make_solver())(None, batch, key)
    roc = np.asarray(_off_cube(None, batch))
    assert roc.min() < -0.1 and roc.max() > 1.1
    np.testing.assert_array_equal(np.asarray(off["pred_roc"]), np.clip(roc, 0.0, 1.0))

    def clipped(variables, batch):
        return jnp.clip(_off_cube(variables, batch), 0.0, 1.0)

    same = make_pose_step(clipped, make_solver())(None, batch, key)
    for name in ("pred_rel_pose", "pred_pose", "inlier_ratio", "valid"):
        np.testing.assert_array_equal(np.asarray(off[name]), np.asarray(same[name]), name)


def test_ground_truth_roc_gives_the_record_pose(batch):
    key = jax.random.key_data(jax.random.key(1))
    out = make_pose_step(oracle_predictor, make_solver())(None, batch, key)
    assert np.asarray(out["valid"]).all()
    rel = np.asarray(batch["rel_pose"], np.float64)
    np.testing.assert_allclose(np.asarray(out["pred_rel_pose"]), rel, atol=2e-3)
    want = rel @ np.asarray(batch["ref_pose"], np.float64)
    np.testing.assert_allclose(np.asarray(out["pred_pose"]), want, atol=2e-3)
    counts = np.asarray(batch["query_mask"]).reshape(2, -1).sum(1)
    np.testing.assert_array_equal(np.asarray(out["num_points"]), counts)


def test_too_few_query_pixels_fall_back_to_the_reference_pose(batch):
    key = jax.random.key_data(jax.random.key(2))
    counts = np.asarray(batch["query_mask"]).reshape(2, -1).sum(1)
    step = make_pose_step(oracle_predictor, make_solver(), min_points=int(counts[0]) + 1)
    out = step(None, batch, key)
    assert not bool(out["valid"][0]) and float(out["inlier_ratio"][0]) == 0.0
    np.testing.assert_array_equal(np.asarray(out["pred_rel_pose"][0]), np.eye(4))
    np.testing.assert_allclose(
        np.asarray(out["pred_pose"][0]), np.asarray(batch["ref_pose"][0]), atol=1e-6
    )
