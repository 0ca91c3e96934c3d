"""The metric registry (o2a_jax.eval.metric_registry) is what scoring and the tables read.

Protects: every protocol names only registered metrics (and the protocols' `Metric` type lists
exactly them); each metric's failure values cover exactly the fields its per-pair function
fills (so a failed target's row has every column a scored row has), errors +inf and
correctness 0; the per-pair numbers on a hand-derived case (a pure translation of the
estimate); the table's columns come from the registry, so a metric added there appears.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import get_args

import numpy as np
import pytest

from o2a_jax.eval import metric_registry as reg
from o2a_jax.eval import scoring
from o2a_jax.eval.protocols import PROTOCOLS, Metric
from o2a_jax.metrics.tables import Column

K = np.array([[500.0, 0.0, 32.0], [0.0, 500.0, 24.0], [0.0, 0.0, 1.0]])


def _pairs(shift_m: float, mode: str = "default") -> reg.ObjectPairs:
    """Two pairs of a 10 cm object whose estimates are the truth moved `shift_m` along x."""
    rng = np.random.default_rng(0)
    gt = np.tile(np.eye(4), (2, 1, 1))
    gt[:, :3, 3] = [[0.0, 0.0, 0.7], [0.02, -0.01, 0.9]]
    est = gt.copy()
    est[:, 0, 3] += shift_m
    points = rng.uniform(-0.05, 0.05, (50, 3))
    model = scoring.ObjectModel(1, points, 0.1)
    record = {"query_K_full": K, "ref_K_full": K}
    outcomes = [SimpleNamespace(record=record, query_view=None)] * 2
    protocol = SimpleNamespace(metrics=tuple(reg.METRICS))
    return reg.ObjectPairs(outcomes, est, gt, model, protocol, mode, None)


def test_protocols_name_only_registered_metrics():
    assert set(get_args(Metric)) == set(reg.METRICS)
    for name, protocol in PROTOCOLS.items():
        assert set(protocol.metrics) <= set(reg.METRICS), name
    assert set(reg.ROW_METRICS) <= set(reg.METRICS)


@pytest.mark.parametrize("mode", ["default", "official"])
@pytest.mark.parametrize("name", sorted(reg.METRICS))
def test_failure_values_cover_exactly_the_per_pair_fields(name, mode):
    spec = reg.METRICS[name]
    scored = spec.per_pair(_pairs(0.003, mode))
    failed = spec.failure(mode, False)
    assert set(failed) == set(scored)
    assert all(len(v) == 2 for v in scored.values())
    for field, value in failed.items():
        if field.endswith(("_m", "_deg", "_cm", "_mm", "_px")):
            assert value == float("inf"), field
        elif field not in ("vsd", "image_width", "ar_vsd"):
            assert value == 0, field
    if name == "ar":
        assert spec.failure(mode, True)["ar_vsd"] == 0.0  # VSD computed for the object: a 0


def test_a_translated_estimate_has_the_hand_derived_errors():
    near, far = _pairs(0.004), _pairs(0.02)
    add = reg.METRICS["auc_add"].per_pair(near)["add_m"]
    np.testing.assert_allclose(add, [0.004, 0.004], rtol=1e-6)  # every point moves 4 mm
    adds = reg.METRICS["auc_adds"].per_pair(near)["adds_m"]
    assert all(0.0 <= a <= 0.004 * (1 + 1e-6) for a in adds)  # nearest point: at most the shift
    assert reg.METRICS["add_01d"].per_pair(near)["add_01d_correct"] == [1, 1]  # 4 mm <= 1 cm
    assert reg.METRICS["add_01d"].per_pair(far)["add_01d_correct"] == [0, 0]  # 2 cm > 1 cm
    nm = reg.METRICS["nm_cm"].per_pair(far)
    np.testing.assert_allclose(nm["trans_cm"], [2.0, 2.0], rtol=1e-6)
    np.testing.assert_allclose(nm["rot_deg"], [0.0, 0.0], atol=1e-6)
    assert nm["5deg5cm"] == [1, 1]


def test_table_columns_come_from_the_registry(monkeypatch):
    protocol = SimpleNamespace(metrics=("add_01d", "toy"))
    toy = reg.MetricSpec(
        per_pair=lambda pairs: {"toy": [1.0] * len(pairs.outcomes)},
        failure=lambda mode, with_vsd: {"toy": 0.0},
        columns=lambda mode, results: [Column("TOY", "toy")],
    )
    monkeypatch.setitem(reg.METRICS, "toy", toy)
    columns = scoring.table_columns(protocol, "default", [])
    assert [c.name for c in columns] == ["ADD(S)-0.1d", "TOY"]
    assert reg.row_metrics(protocol) == (*reg.ROW_METRICS, "toy")
