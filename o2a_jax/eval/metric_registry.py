"""The evaluation metrics by name: what each computes per pair, its values for a target without
a pose, and its columns in the summary table.

A protocol names its metrics (`EvalProtocol.metrics`, keys of `METRICS`). `scoring` computes, one
object's pairs at a time, the per-pair fields of every metric in `ROW_METRICS` (every results
row carries them, whatever the protocol) and of the protocol's own; a failed target gets each of
those metrics' failure values; the summary table takes the columns of the protocol's metrics in
its order. A new metric is one `MetricSpec` here and its name in a protocol.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..geometry.symmetry import symmetry_transforms
from ..metrics import add as add_metrics
from ..metrics import bop, curves, degree_cm
from ..metrics.mode import MetricsMode, max_sym_disc_step
from ..metrics.tables import Column
from ..render.base import Renderer
from .vsd import vsd_error


@dataclass(frozen=True)
class ObjectPairs:
    """The scored pairs of one object.

    outcomes: the runner's `PairOutcome`s; est, gt: estimated and ground-truth object -> query
    camera poses (N, 4, 4), metres; model: the object's `scoring.ObjectModel`; protocol: the
    `EvalProtocol`; mode: the metric mode; renderer: renders model depth for VSD (None: no VSD).
    """

    outcomes: Sequence[Any]
    est: np.ndarray
    gt: np.ndarray
    model: Any
    protocol: Any
    mode: MetricsMode
    renderer: Renderer | None


@dataclass(frozen=True)
class MetricSpec:
    """per_pair(pairs) -> {field: N values}; failure(mode, with_vsd) -> {field: value} for a
    target without a pose (errors +inf, correctness 0; `with_vsd`: VSD is computed for that
    object); columns(mode, results) -> the table's `Column`s."""

    per_pair: Callable[[ObjectPairs], dict[str, Sequence[Any]]]
    failure: Callable[[MetricsMode, bool], dict[str, Any]]
    columns: Callable[[MetricsMode, Sequence[Mapping[str, Any]]], list[Column]]


INF = float("inf")


def _add(p: ObjectPairs) -> dict[str, Sequence[Any]]:
    return {"add_m": add_metrics.add_error(p.est, p.gt, p.model.points, mode=p.mode).tolist()}


def _adds(p: ObjectPairs) -> dict[str, Sequence[Any]]:
    err = add_metrics.adds_error(p.est, p.gt, p.model.points, direction="gt_to_est", mode=p.mode)
    return {"adds_m": err.tolist()}


def _add_01d(p: ObjectPairs) -> dict[str, Sequence[Any]]:
    err = add_metrics.add_or_adds_error(
        p.est, p.gt, p.model.points, symmetric=p.model.symmetric, mode=p.mode
    )
    correct = curves.add_01d_correct(err, p.model.diameter_m)
    return {"adds_01d_m": err.tolist(), "add_01d_correct": [int(c) for c in correct]}


def _degree_cm_labels(mode: MetricsMode) -> list[str]:
    return [degree_cm.degree_cm_label(n, m) for n, m in degree_cm.degree_cm_thresholds(mode)]


def _nm_cm(p: ObjectPairs) -> dict[str, Sequence[Any]]:
    rot, trans = degree_cm.rotation_translation_errors(
        p.est,
        p.gt,
        symmetry=p.model.nocs_symmetry,
        mode=p.mode,  # type: ignore[arg-type]
    )
    flags = degree_cm.degree_cm_correct(rot, trans, degree_cm.degree_cm_thresholds(p.mode))
    out: dict[str, Sequence[Any]] = {"rot_deg": rot.tolist(), "trans_cm": trans.tolist()}
    out.update({k: [int(x) for x in v] for k, v in flags.items()})
    return out


def _nm_cm_failure(mode: MetricsMode, with_vsd: bool) -> dict[str, Any]:
    del with_vsd
    return {"rot_deg": INF, "trans_cm": INF, **dict.fromkeys(_degree_cm_labels(mode), 0)}


def _nm_cm_columns(mode: MetricsMode, results: Sequence[Mapping[str, Any]]) -> list[Column]:
    del results
    return [
        Column(label.replace("deg", "°").replace("cm", " cm"), label)
        for label in _degree_cm_labels(mode)
    ]


def image_width(outcome: Any) -> int | None:
    """Width (px) of the query's full image, or None without the full query view."""
    view = outcome.query_view
    return None if view is None else int(np.asarray(view.rgb).shape[1])


def metric_intrinsics(outcome: Any, mode: MetricsMode) -> np.ndarray:
    """The 3x3 K that MSPD and VSD project with: each query image's own (default mode, as the
    BOP toolkit), the reference image's in official mode (as the official evaluator)."""
    key = "ref_K_full" if mode == "official" else "query_K_full"
    return np.asarray(outcome.record[key], np.float64)


def _ar(p: ObjectPairs) -> dict[str, Sequence[Any]]:
    """Per-pair MSSD, MSPD, VSD errors and per-pair AR parts (BOP, evaluation.md §6)."""
    model, mode = p.model, p.mode
    info = model.models_info if model.models_info is not None else {}
    sym, count = symmetry_transforms(info, max_sym_disc_step=max_sym_disc_step(mode))
    K = np.stack([metric_intrinsics(o, mode) for o in p.outcomes])
    mssd = bop.mssd_error(p.est, p.gt, model.points, sym, count, mode=mode)
    mspd = bop.mspd_error(p.est, p.gt, model.points, K, sym, count, mode=mode)
    mssd_ok = bop.mssd_correct(mssd, model.diameter_m)
    # [O2A] the official evaluator renders VSD from the float16 poses it scores MSSD / MSPD with
    vsd_est, vsd_gt = (
        (bop.official_pose_m(p.est), bop.official_pose_m(p.gt))
        if mode == "official"
        else (p.est, p.gt)
    )
    keys = ("mssd_mm", "mspd_px", "vsd", "image_width", "ar_mssd", "ar_mspd", "ar_vsd", "ar")
    out: dict[str, list] = {k: [] for k in keys}
    for row, o in enumerate(p.outcomes):
        width = image_width(o)
        mspd_ok = bop.mspd_correct(
            mspd[row : row + 1], width or bop.MSPD_REFERENCE_WIDTH, mode=mode
        )[0]
        vsd = _vsd(p, o, vsd_est[row], vsd_gt[row], K[row])
        parts = [float(mssd_ok[row].mean()), float(mspd_ok.mean())]
        ar_vsd = None
        if vsd is not None:
            ar_vsd = float(bop.vsd_correct(vsd[None])[0].mean())
            parts.append(ar_vsd)
        out["mssd_mm"].append(float(mssd[row]))
        out["mspd_px"].append(float(mspd[row]))
        out["vsd"].append(None if vsd is None else [float(v) for v in vsd])
        out["image_width"].append(width)
        out["ar_mssd"].append(parts[0])
        out["ar_mspd"].append(parts[1])
        out["ar_vsd"].append(ar_vsd)
        out["ar"].append(float(np.mean(parts)))
    return out


def _vsd(p: ObjectPairs, outcome: Any, est: np.ndarray, gt: np.ndarray, K: np.ndarray):
    """VSD errors (10,) of one pair, or None without renderer, mesh or query depth; all 1 (a
    miss) for a pose that is not finite, an official-mode float16 overflow (evaluation.md §6.4)."""
    if p.renderer is None or p.model.mesh is None or outcome.query_view is None:
        return None
    if not (np.isfinite(est).all() and np.isfinite(gt).all()):
        return np.ones(len(bop.VSD_TAUS))
    depth = np.asarray(outcome.query_view.depth, np.float64)
    return vsd_error(p.renderer, p.model.mesh, est, gt, depth, K, p.model.diameter_m)


def _ar_failure(mode: MetricsMode, with_vsd: bool) -> dict[str, Any]:
    del mode
    return {
        "mssd_mm": INF, "mspd_px": INF, "vsd": None, "image_width": None,
        "ar_mssd": 0.0, "ar_mspd": 0.0, "ar_vsd": 0.0 if with_vsd else None, "ar": 0.0,
    }  # fmt: skip


AR_BOP = Column("AR", parts=("ar_vsd", "ar_mssd", "ar_mspd"), optional=True)
"""BOP's AR: the mean of AR_VSD, AR_MSSD and AR_MSPD (evaluation.md §6.5)."""
AR_WITHOUT_VSD = Column("AR(MSSD,MSPD)", parts=("ar_mssd", "ar_mspd"))
"""The AR of MSSD and MSPD alone, for objects without VSD (no mesh, no test depth)."""
AR_COLUMN_PARTS = {
    c.name: tuple(part.removeprefix("ar_") for part in c.parts) for c in (AR_BOP, AR_WITHOUT_VSD)
}
"""The parts each AR column averages (stated in results.json), named from its `parts`."""


def objects_with_vsd(results: Sequence[Mapping[str, Any]]) -> tuple[set, set]:
    """(object ids whose every row has AR_VSD, the other object ids)."""
    lacking = {r["obj_id"] for r in results if r.get("ar_vsd") is None}
    return {r["obj_id"] for r in results} - lacking, lacking


def _ar_columns(mode: MetricsMode, results: Sequence[Mapping[str, Any]]) -> list[Column]:
    """AR columns by the parts the objects have: "AR" (VSD, MSSD, MSPD) when every object has
    VSD, "AR(MSSD,MSPD)" when none has; a mixed table shows both, "AR" and AR_VSD with no
    entry for the objects (and no summary rows) without VSD."""
    del mode
    with_vsd, without = objects_with_vsd(results)
    parts = [Column("AR_MSSD", "ar_mssd"), Column("AR_MSPD", "ar_mspd")]
    vsd = Column("AR_VSD", "ar_vsd", optional=True)
    if not without:
        return [AR_BOP, *parts, vsd]
    if not with_vsd:
        return [AR_WITHOUT_VSD, *parts]
    return [AR_BOP, AR_WITHOUT_VSD, *parts, vsd]


def _fixed(*columns: Column) -> Callable[[MetricsMode, Sequence[Mapping[str, Any]]], list]:
    return lambda mode, results: list(columns)


METRICS: dict[str, MetricSpec] = {
    "auc_add": MetricSpec(
        _add,
        lambda mode, vsd: {"add_m": INF},
        _fixed(Column("ADD AUC", "add_m", reduce=curves.vocap_auc)),
    ),
    "auc_adds": MetricSpec(
        _adds,
        lambda mode, vsd: {"adds_m": INF},
        _fixed(Column("ADD-S AUC", "adds_m", reduce=curves.vocap_auc)),
    ),
    "add_01d": MetricSpec(
        _add_01d,
        lambda mode, vsd: {"adds_01d_m": INF, "add_01d_correct": 0},
        _fixed(Column("ADD(S)-0.1d", "add_01d_correct")),
    ),
    "nm_cm": MetricSpec(
        _nm_cm,
        _nm_cm_failure,
        _nm_cm_columns,
    ),
    "ar": MetricSpec(_ar, _ar_failure, _ar_columns),
}
"""Metric name -> its spec (the names a protocol's `metrics` may hold)."""

ROW_METRICS = ("auc_add", "auc_adds", "add_01d", "nm_cm")
"""Metrics every results row carries, whatever the protocol reports (they are cheap); others
(AR: MSSD, MSPD, VSD renders) only where the protocol lists them."""


def row_metrics(protocol: Any) -> tuple[str, ...]:
    """The metrics whose per-pair fields the rows of `protocol` carry, in field order."""
    return ROW_METRICS + tuple(m for m in protocol.metrics if m not in ROW_METRICS)
