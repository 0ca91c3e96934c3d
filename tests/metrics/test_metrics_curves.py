"""AUC curves and ADD(S)-0.1d recall against hand values, the literal VOCap loop and integrals."""

import numpy as np
import pytest

from o2a_jax.metrics.curves import (
    accuracy_curve,
    add_01d_correct,
    add_01d_recall,
    foundationpose_auc,
    recall_at_thresholds,
    vocap_auc,
)


def _vocap_loop(errors, tau=0.1):
    """PoseCNN's VOCap written out (errors >= tau dropped, docs/evaluation.md §3.1's strict m)."""
    rec = np.sort(np.asarray(errors, float))
    n = len(rec)
    prec = np.arange(1, n + 1) / n
    keep = rec < tau
    rec, prec = rec[keep], prec[keep]
    mrec = np.concatenate([[0.0], rec, [tau]])
    mpre = np.concatenate([[0.0], prec, prec[-1:]])
    for i in range(1, len(mpre)):
        mpre[i] = max(mpre[i], mpre[i - 1])
    idx = np.where(mrec[1:] != mrec[:-1])[0] + 1
    return float(np.sum((mrec[idx] - mrec[idx - 1]) * mpre[idx]) / tau)


def _right_endpoint_integral(errors, tau=0.1, steps=400_000):
    """Midpoint rule of the curve equal to k/n on (e_(k-1), e_(k)], k <= m, then m/n."""
    e = np.sort(np.asarray(errors, float))
    n, m = len(e), int(np.sum(e < tau))
    x = (np.arange(steps) + 0.5) * tau / steps
    below = np.searchsorted(e[:m], x, side="left")  # #{e_(k) < x}, k <= m
    value = np.where(below < m, below + 1, m) / n
    return float(value.mean())


def test_vocap_hand_derived_value():
    # m = 2 of n = 3 below 0.1: mean(0.8, 0.5, 0) + 0.05 / (3 * 0.1) = 0.4333 + 0.1667 = 0.6.
    assert vocap_auc([0.02, 0.05, 0.2]) == pytest.approx(0.6, abs=1e-15)
    assert vocap_auc([0.0505]) == pytest.approx(1.0, abs=1e-15)  # one sample: full area
    assert vocap_auc([0.0, 0.0]) == 1.0
    assert vocap_auc([0.1, 0.3, np.inf]) == 0.0  # m = 0 (0.1 itself is not < 0.1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_vocap_closed_form_matches_loop_and_numerical_integral(seed):
    rng = np.random.default_rng(seed)
    errors = rng.exponential(0.04, size=37)
    errors[:3] = errors[3]  # ties
    errors[5] = np.inf
    auc = vocap_auc(errors)
    assert auc == pytest.approx(_vocap_loop(errors), abs=1e-12)
    assert auc == pytest.approx(_right_endpoint_integral(errors), abs=1e-4)


def test_foundationpose_auc_is_the_trapezoid_of_the_inclusive_curve():
    rng = np.random.default_rng(3)
    errors = rng.uniform(0, 0.15, size=50)
    taus = np.arange(101) * 0.001
    curve = np.array([np.mean(errors <= t) for t in taus])
    want = sum((curve[i] + curve[i + 1]) / 2 * 0.001 for i in range(100)) / 0.1
    assert foundationpose_auc(errors) == pytest.approx(want, abs=1e-12)
    # One error of 50.5 mm: A = 0 up to 50 mm, 1 from 51 mm: (0.5 * 1 + 49) mm / 100 mm.
    assert foundationpose_auc([0.0505]) == pytest.approx(0.495, abs=1e-12)


def test_vocap_and_foundationpose_agree_within_half_a_point_for_many_samples():
    rng = np.random.default_rng(4)
    errors = rng.gamma(2.0, 0.015, size=400)
    assert abs(vocap_auc(errors) - foundationpose_auc(errors)) < 0.005


def test_add_01d_is_inclusive_at_exactly_a_tenth_of_the_diameter():
    d = 0.5
    errors = np.array([0.1 * d, np.nextafter(0.1 * d, 1.0), 0.0, 0.3])
    np.testing.assert_array_equal(add_01d_correct(errors, d), [True, False, True, False])
    assert add_01d_recall(errors, d) == 0.5
    per_pair = add_01d_correct([0.01, 0.01], np.array([0.05, 0.2]))
    np.testing.assert_array_equal(per_pair, [False, True])


def test_recall_at_thresholds_strict_and_inclusive():
    errors = [1.0, 2.0, 3.0, 4.0]
    np.testing.assert_allclose(recall_at_thresholds(errors, [2.0, 5.0], strict=True), [0.25, 1])
    np.testing.assert_allclose(recall_at_thresholds(errors, [2.0, 0.5], strict=False), [0.5, 0])
    np.testing.assert_allclose(accuracy_curve(errors, [3.0]), [0.75])


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: vocap_auc([]), "errors"),
        (lambda: vocap_auc([0.1, np.nan]), "errors"),
        (lambda: vocap_auc([-0.1]), "errors"),
        (lambda: vocap_auc([0.1], max_threshold=0.0), "max_threshold"),
        (lambda: foundationpose_auc([0.1], num_thresholds=1), "num_thresholds"),
        (lambda: add_01d_correct([0.1], 0.0), "diameters_m"),
        (lambda: add_01d_correct([0.1, 0.2], [0.1, 0.2, 0.3]), "diameters_m"),
        (lambda: recall_at_thresholds([0.1], [[0.1]], strict=True), "thresholds"),
    ],
)
def test_bad_input_raises_value_error_naming_the_argument(call, match):
    with pytest.raises(ValueError, match=match):
        call()
