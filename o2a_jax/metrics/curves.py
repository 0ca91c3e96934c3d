"""Accuracy-threshold curves over per-pair errors: ADD / ADD-S AUC and ADD(S)-0.1d recall.

Errors are 1-D arrays of non-negative per-pair errors in metres (`inf` allowed, e.g. for a
failed estimate; NaN is an error). Results are fractions in [0, 1] (tables report x 100).

* `vocap_auc` (docs/evaluation.md §3.1, PoseCNN "VOCap", used per object by One2Any's YCB-V tables):
  exact integral of the step curve that takes the value k/n on (e_(k-1), e_(k)], up to
  `max_threshold` (0.1 m), normalised by it. Closed form, with m = #{e < max_threshold}:
  `mean_i max(0, 1 - e_i / tau) + e_(m) / (n tau)` (0 if m = 0).
* `foundationpose_auc`: A(tau) = fraction with e <= tau at tau = 0, 1, ..., 100 mm, trapezoid
  rule, divided by the range.
* `add_01d_correct` / `add_01d_recall` (docs/evaluation.md §3.2): e <= 0.1 d (inclusive), d the BOP
  diameter in metres.
* `recall_at_thresholds`: fraction of errors below (strict) or at most (inclusive) each threshold.
"""

from __future__ import annotations

import numpy as np

AUC_MAX_THRESHOLD_M = 0.1
FOUNDATIONPOSE_NUM_THRESHOLDS = 101
ADD_DIAMETER_FRACTION = 0.1


def _errors(errors, name: str = "errors") -> np.ndarray:
    e = np.asarray(errors, dtype=np.float64)
    if e.ndim != 1 or e.shape[0] == 0:
        raise ValueError(f"{name}: expected a non-empty 1-D array of errors, got shape {e.shape}")
    if np.any(np.isnan(e)) or np.any(e < 0):
        raise ValueError(f"{name}: expected non-negative errors (inf allowed), got NaN or < 0")
    return e


def _positive(value: float, name: str) -> float:
    value = float(value)
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"{name}: expected a positive finite number, got {value}")
    return value


def vocap_auc(errors, *, max_threshold: float = AUC_MAX_THRESHOLD_M) -> float:
    """VOCap AUC in [0, 1] of per-pair errors (metres) up to `max_threshold` (metres)."""
    e = _errors(errors)
    tau = _positive(max_threshold, "max_threshold")
    below = e[e < tau]
    if below.size == 0:
        return 0.0
    n = e.shape[0]
    return float(np.mean(np.maximum(0.0, 1.0 - e / tau)) + below.max() / (n * tau))


def accuracy_curve(errors, thresholds) -> np.ndarray:
    """A(tau): fraction of errors <= tau, for each of `thresholds` (T,); returns (T,) float64."""
    return recall_at_thresholds(errors, thresholds, strict=False)


def foundationpose_auc(
    errors,
    *,
    max_threshold: float = AUC_MAX_THRESHOLD_M,
    num_thresholds: int = FOUNDATIONPOSE_NUM_THRESHOLDS,
) -> float:
    """FoundationPose-style AUC in [0, 1]: trapezoid over `linspace(0, max, num)` of A(tau)."""
    tau = _positive(max_threshold, "max_threshold")
    if int(num_thresholds) < 2:
        raise ValueError(f"num_thresholds: expected at least 2, got {num_thresholds}")
    thresholds = np.linspace(0.0, tau, int(num_thresholds))
    curve = accuracy_curve(errors, thresholds)
    return float(np.trapezoid(curve, thresholds) / tau)


def recall_at_thresholds(errors, thresholds, *, strict: bool) -> np.ndarray:
    """(T,) fraction of `errors` with e < tau (`strict`) or e <= tau, for each tau (T,)."""
    e = _errors(errors)
    t = np.asarray(thresholds, dtype=np.float64)
    if t.ndim != 1 or np.any(np.isnan(t)):
        raise ValueError(f"thresholds: expected a 1-D array of numbers, got shape {t.shape}")
    hit = e[:, None] < t[None, :] if strict else e[:, None] <= t[None, :]
    return hit.mean(axis=0)


def add_01d_correct(
    errors_m, diameters_m, *, fraction: float = ADD_DIAMETER_FRACTION
) -> np.ndarray:
    """(P,) bool: ADD(S) error <= fraction * diameter (inclusive); diameters scalar or (P,), m."""
    e = _errors(errors_m, "errors_m")
    fraction = _positive(fraction, "fraction")
    d = np.asarray(diameters_m, dtype=np.float64)
    if np.any(~np.isfinite(d)) or np.any(d <= 0):
        raise ValueError(f"diameters_m: expected positive finite diameters in metres, got {d}")
    if d.shape not in ((), e.shape):
        raise ValueError(f"diameters_m: expected a scalar or shape {e.shape}, got {d.shape}")
    return e <= fraction * d


def add_01d_recall(errors_m, diameters_m, *, fraction: float = ADD_DIAMETER_FRACTION) -> float:
    """ADD(S)-0.1d recall in [0, 1]: the mean of `add_01d_correct`."""
    return float(add_01d_correct(errors_m, diameters_m, fraction=fraction).mean())
