"""Targets without a scored pose: why they failed, and their rows in the results.

The BOP convention counts a target without an estimate as an error, and the benchmarks score
every query with at least one object pixel, so no target leaves the tables. A target fails when
  - its pair record cannot be built (no object pixel with valid depth, an unreadable file: the
    source's `SampleSkipped` reason, e.g. "query_too_few_pixels");
  - indexing the dataset found no usable pair for it (a listed target or pair-list line whose
    annotation is broken or missing: "index: <reason>");
  - the solver cannot fit a pose (fewer than 5 points, or RANSAC reports failure:
    `SOLVER_FAILED`), under the "failure" policy. Under the "official" policy such a query is
    scored with the official fallback pose T_ref instead (identity relative pose; the official
    evaluate keeps it in every metric), so the counts match the official code.

A failure row carries the ids, `scored` False and the reason; every error is +inf (null in
results.json), every correctness flag and per-pair AR part 0.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from .runner import PairMeta

UNSCORABLE_POLICIES = ("failure", "official")
SOLVER_FAILED = "solver_failed"
INDEX_PREFIX = "index: "


@dataclass(frozen=True)
class FailedTarget:
    """One target without a scored pose.

    meta: its ids (the reference ids are those of the pair it would have had, 0 if none);
    reason: why (a `o2a_jax.data.skips` reason, `SOLVER_FAILED`, or "index: <reason>");
    detail: which file / field / point count; index: its source index (None when it failed
    while the dataset was indexed).
    """

    meta: PairMeta
    reason: str
    detail: str = ""
    index: int | None = None


def check_policy(policy: str) -> str:
    """`policy` if it is one of UNSCORABLE_POLICIES, else ValueError naming the flag."""
    if policy not in UNSCORABLE_POLICIES:
        raise ValueError(f"--unscorable: expected one of {UNSCORABLE_POLICIES}, got {policy!r}")
    return policy


def default_policy(metrics_mode: str) -> str:
    """The policy of a metrics mode: "official" keeps the official fallback pose."""
    return "official" if metrics_mode == "official" else "failure"


def failure_row(
    target: FailedTarget,
    *,
    metric_fields: Mapping[str, Any],
    model_fields: Mapping[str, Any] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The results row of `target`: ids, reason, and the metrics' failure values.

    metric_fields: every per-pair metric field with its failure value (errors +inf,
    correctness flags and AR parts 0: `metric_registry.MetricSpec.failure`); model_fields:
    diameter_m / symmetric of the object when its model is known; extra: fields the caller
    keeps (e.g. the solver's fallback poses of an unsolvable query).
    """
    m = target.meta
    row: dict[str, Any] = {
        "index": target.index,
        "scene_id": m.scene_id,
        "im_id": m.im_id,
        "obj_id": int(m.obj_id),
        "ref_scene_id": m.ref_scene_id,
        "ref_im_id": m.ref_im_id,
        "sequence": m.sequence,
        "scored": False,
        "failure": target.reason,
        "failure_detail": target.detail,
        "valid": False,
        "inlier_ratio": 0.0,
        "num_points": 0,
        "time_s": None,
        "diameter_m": None,
        "symmetric": False,
        "pred_rel_pose": None,
        "gt_rel_pose": None,
        "pred_pose": None,
        "gt_pose": None,
    }
    row.update(dict(model_fields or {}))
    row.update(dict(extra or {}))
    row.update(dict(metric_fields))
    return row


def counts_by_reason(results) -> dict[str, int]:
    """{reason: failure rows} of results rows, sorted by reason."""
    out: dict[str, int] = {}
    for r in results:
        if not r.get("scored", True):
            out[r["failure"]] = out.get(r["failure"], 0) + 1
    return dict(sorted(out.items()))
