"""Per-pair errors of the evaluated poses and the per-protocol summary tables.

Every number comes from `o2a_jax.metrics` (ADD family, curves, n°m-cm, MSSD / MSPD / AR,
tables) and `o2a_jax.eval.vsd`, through the metrics by name of `metric_registry`; this module
groups the pairs by object, builds the results rows (scored and failed) and lays out the
tables. An unsolvable query under the "failure" policy gets no metric computed at all.

Per-pair fields (all JSON-able; metres unless named otherwise):
  add_m, adds_m (ADD-S, GT -> estimate: the ADI of the AUC), adds_01d_m (the ADD(S) error of
  ADD(S)-0.1d, direction by mode), add_01d_correct (0/1), rot_deg, trans_cm,
  "<n>deg<m>cm" flags (0/1), and with AR: mssd_mm, mspd_px, vsd (10 errors, one per tau, or
  None), ar_mssd, ar_mspd, ar_vsd (per-pair mean correctness), ar (mean of the available ones;
  the table's AR columns average the parts each object has, `metric_registry._ar_columns`);
  scored (False for a failed target, `failures`) and failure (its reason, else None).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..geometry.pose import relative_pose
from ..geometry.symmetry import is_symmetric
from ..metrics.mode import MetricsMode, check_mode
from ..metrics.tables import Column, MetricsTable, build_table
from ..render.base import Renderer
from ..render.mesh import Mesh
from .failures import SOLVER_FAILED, FailedTarget, check_policy, counts_by_reason, failure_row
from .metric_registry import (
    AR_BOP,
    AR_COLUMN_PARTS,
    AR_WITHOUT_VSD,
    METRICS,
    ObjectPairs,
    objects_with_vsd,
    row_metrics,
)
from .protocols import EvalProtocol
from .runner import PairOutcome
from .vsd import check_vsd_renderer


@dataclass(frozen=True)
class ObjectModel:
    """What the metrics need to know about one object.

    points: (N, 3) model points, metres, model frame (all CAD vertices for the paper metrics).
    diameter_m: object diameter, metres (ADD-0.1d, MSSD, VSD normalisation).
    models_info: the BOP `models_info.json` entry (mm), or None (no symmetry).
    mesh: triangle mesh for VSD, or None (VSD then not computed).
    nocs_symmetry: n°m-cm symmetry kind ("none", "y_axis", "y_flip"; NOCS categories).
    """

    obj_id: int
    points: np.ndarray
    diameter_m: float
    models_info: Mapping[str, Any] | None = None
    mesh: Mesh | None = None
    nocs_symmetry: str = "none"

    @property
    def symmetric(self) -> bool:
        return self.models_info is not None and is_symmetric(self.models_info)


def score_outcomes(
    outcomes: Sequence[PairOutcome],
    models: Mapping[int, ObjectModel],
    protocol: EvalProtocol,
    *,
    mode: MetricsMode = "default",
    renderer: Renderer | None = None,
    unscorable: str = "failure",
) -> list[dict[str, Any]]:
    """Per-pair result dicts (ids, poses, validity, every error of the module docstring).

    Args:
      outcomes: the runner's outcomes.
      models: obj_id -> ObjectModel for every object in `outcomes`.
      protocol: decides whether AR (MSSD, MSPD, VSD) is computed.
      mode: metric mode ("default" [DEF] / "official" [O2A]).
      renderer: renders model depth for VSD without back-face culling (`vsd.vsd_renderer()`;
        a culling one is refused before any metric runs); None: VSD skipped, AR over MSSD
        and MSPD.
      unscorable: "failure": an invalid outcome (the solver found no pose) is a failure row
        (`failures.failure_row`, reason SOLVER_FAILED, its fallback poses kept for reference);
        "official": it is scored with its fallback pose T_ref, as the official code does.
    """
    check_mode(mode)
    check_policy(unscorable)
    if renderer is not None:
        check_vsd_renderer(renderer)
    by_obj: dict[int, list[int]] = {}
    for i, o in enumerate(outcomes):
        by_obj.setdefault(int(o.meta.obj_id), []).append(i)
    missing = sorted(set(by_obj) - set(models))
    if missing:
        raise ValueError(f"models: no ObjectModel for object ids {missing}")
    results: list[dict[str, Any] | None] = [None] * len(outcomes)
    for obj_id, idx in by_obj.items():
        failed, scorable = [], []
        for i in idx:
            (failed if not outcomes[i].valid and unscorable == "failure" else scorable).append(i)
        for i in failed:  # no metric is computed for them (no VSD render)
            o = outcomes[i]
            target = FailedTarget(o.meta, SOLVER_FAILED, f"{o.num_points} points", o.index)
            results[i] = _failure_row(
                target, models, protocol, mode, renderer, extra=_pose_fields(o)
            )
        group = [outcomes[i] for i in scorable]
        rows = _scored_rows(group, models[obj_id], protocol, mode, renderer) if group else []
        for i, row in zip(scorable, rows, strict=True):
            results[i] = row
    return [r for r in results if r is not None]


def _scored_rows(
    group: Sequence[PairOutcome], model: ObjectModel, protocol, mode, renderer
) -> list[dict[str, Any]]:
    """The scored rows of one object's outcomes: ids, poses and every row metric."""
    est = np.stack([o.pred_pose for o in group])
    gt = np.stack([np.asarray(o.record["query_pose"], np.float64) for o in group])
    pairs = ObjectPairs(group, est, gt, model, protocol, mode, renderer)
    fields: dict[str, Sequence[Any]] = {}
    for name in row_metrics(protocol):
        fields.update(METRICS[name].per_pair(pairs))
    rows = []
    for row, o in enumerate(group):
        res = {
            "index": o.index,
            "scene_id": o.meta.scene_id,
            "im_id": o.meta.im_id,
            "obj_id": int(o.meta.obj_id),
            "ref_scene_id": o.meta.ref_scene_id,
            "ref_im_id": o.meta.ref_im_id,
            "sequence": o.meta.sequence,
            "valid": o.valid,
            "inlier_ratio": o.inlier_ratio,
            "diameter_m": float(model.diameter_m),
            "symmetric": model.symmetric,
            **_pose_fields(o),
        }
        res.update({k: v[row] for k, v in fields.items()})
        res.update(scored=True, failure=None)
        rows.append(res)
    return rows


def _pose_fields(o: PairOutcome) -> dict[str, Any]:
    """An outcome's poses (lists) and solver / timing fields, kept in its row even when the
    row is a failure (the solver's fallback pose of an unsolvable query)."""
    gt = np.asarray(o.record["query_pose"], np.float64)
    return {
        "num_points": o.num_points,
        "time_s": o.time_s,
        "pred_rel_pose": o.pred_rel_pose.tolist(),
        "gt_rel_pose": relative_pose(np.asarray(o.record["ref_pose"], np.float64), gt).tolist(),
        "pred_pose": np.asarray(o.pred_pose).tolist(),
        "gt_pose": gt.tolist(),
    }


def _failure_row(target, models, protocol, mode, renderer, extra=None) -> dict[str, Any]:
    model = models.get(int(target.meta.obj_id))
    fields = None
    if model is not None:
        fields = {"diameter_m": float(model.diameter_m), "symmetric": model.symmetric}
    with_vsd = (
        "ar" in protocol.metrics
        and renderer is not None
        and model is not None
        and model.mesh is not None
    )
    metric_fields: dict[str, Any] = {}
    for name in row_metrics(protocol):
        metric_fields.update(METRICS[name].failure(mode, with_vsd))
    return failure_row(target, metric_fields=metric_fields, model_fields=fields, extra=extra)


def failure_results(
    targets: Sequence[FailedTarget],
    models: Mapping[int, ObjectModel],
    protocol: EvalProtocol,
    *,
    mode: MetricsMode = "default",
    renderer: Renderer | None = None,
) -> list[dict[str, Any]]:
    """The results rows of targets without a pose (`failures.failure_row`): in every metric a
    failure; `models` may lack an object that only has failed targets."""
    check_mode(mode)
    return [_failure_row(t, models, protocol, mode, renderer) for t in targets]


def table_columns(protocol: EvalProtocol, mode: MetricsMode, results: Sequence[Mapping]) -> list:
    """The columns of the protocol's table: each of its metrics' (`metric_registry`), in its
    order."""
    return [c for name in protocol.metrics for c in METRICS[name].columns(mode, results)]


# Column name -> paper metric key of `paper_numbers.PAPER_TABLES`.
PAPER_METRIC = {"ADD(S)-0.1d": "add_01d", "ADD-S AUC": "auc_adds", "ADD AUC": "auc_add", "AR": "ar"}


def summary_table(
    results: Sequence[Mapping[str, Any]], protocol: EvalProtocol, mode: MetricsMode
) -> MetricsTable:
    """The per-object table with group, mean and (AUC protocols) pooled rows."""
    groups = None
    present = {int(r["obj_id"]) for r in results}
    if protocol.groups:
        groups = {g: m for g, m in protocol.groups.items() if set(m) <= present} or None
    auc = any(m.startswith("auc") for m in protocol.metrics)
    columns = table_columns(protocol, mode, results)
    notes = ar_notes(protocol, columns, results)
    if protocol.pair_mean:
        notes.append("pooled = the mean over all pairs (the paper's mean for this benchmark)")
    return build_table(
        results,
        columns,
        mode=mode,
        labels={k: protocol.object_name(k) for k in present},
        groups=groups,
        pooled=auc or protocol.pair_mean,
        title=protocol.title,
        notes=notes,
    )


AR_WITHOUT_VSD_NOTE = (
    "AR(MSSD,MSPD) is the mean of AR_MSSD and AR_MSPD only: VSD was not computed (no mesh or no "
    "test depth), so it is not the BOP AR (mean of VSD, MSSD and MSPD) the paper reports"
)


def ar_mixed_note(with_vsd: int, total: int) -> str:
    """The note of a table whose objects differ in the AR parts they have."""
    return (
        f"AR (the BOP mean of VSD, MSSD and MSPD) and AR_VSD are given for the {with_vsd} of "
        f"{total} objects with VSD only (the others had no mesh or no test depth), so their "
        "summary rows are empty; AR(MSSD,MSPD) covers every object"
    )


def ar_without_vsd(protocol: EvalProtocol, columns: Sequence[Column]) -> bool:
    """The protocol reports AR and no AR column of the table includes VSD (no object has it:
    "AR(MSSD,MSPD)" alone). A mixed table has the BOP "AR" for its objects with VSD: False;
    `ar_column_parts` says what each AR column averages."""
    names = {c.name for c in columns}
    return "ar" in protocol.metrics and AR_WITHOUT_VSD.name in names and AR_BOP.name not in names


def ar_mixed(protocol: EvalProtocol, columns: Sequence[Column]) -> bool:
    """The table's AR columns differ by object: "AR" for the objects with VSD, "AR(MSSD,MSPD)"
    for every object."""
    names = {c.name for c in columns}
    return "ar" in protocol.metrics and {AR_WITHOUT_VSD.name, AR_BOP.name} <= names


def ar_column_parts(columns: Sequence[Column]) -> dict[str, list[str]]:
    """Each AR column of the table -> the parts it averages (for results.json)."""
    return {c.name: list(AR_COLUMN_PARTS[c.name]) for c in columns if c.name in AR_COLUMN_PARTS}


def ar_notes(protocol: EvalProtocol, columns: Sequence[Column], results) -> list[str]:
    """The table note saying which AR parts the rows average, if not every object has all."""
    if ar_without_vsd(protocol, columns):
        return [AR_WITHOUT_VSD_NOTE]
    if ar_mixed(protocol, columns):
        with_vsd, without = objects_with_vsd(results)
        return [ar_mixed_note(len(with_vsd), len(with_vsd) + len(without))]
    return []


def summarize(
    results: Sequence[Mapping[str, Any]],
    protocol: EvalProtocol,
    mode: MetricsMode,
    *,
    unscorable: str = "failure",
    index_skips: Mapping[str, int] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """JSON summary: counts, the table (unscaled fractions), settings.

    num_pairs: every target in the table (scored or failed); num_scored; num_failed and
    failed_by_reason (`failures`); num_invalid: queries the solver could not solve (failed
    under the "failure" policy, scored with T_ref under "official"); index_skips: what the
    reader left out while indexing (its targets among them are also failure rows);
    ar_columns: each AR column -> the parts it averages; ar_without_vsd: no AR column includes
    VSD (`ar_without_vsd`); ar_note: the table's AR note (`ar_notes`), None when every object
    has the BOP AR.
    """
    if not results:
        raise ValueError("results: no target to evaluate (the source is empty)")
    table = summary_table(results, protocol, mode)
    failed = counts_by_reason(results)
    invalid = sum(
        1 for r in results if not r["valid"] and (r["scored"] or r["failure"] == SOLVER_FAILED)
    )
    timed = [r for r in results if r.get("time_s") is not None]
    times = np.asarray([r["time_s"] for r in timed])
    return {
        "dataset": protocol.name,
        "title": protocol.title,
        "metrics_mode": mode,
        "unscorable": unscorable,
        "num_pairs": len(results),
        "num_scored": sum(1 for r in results if r["scored"]),
        "num_failed": int(sum(failed.values())),
        "failed_by_reason": failed,
        "num_invalid": invalid,
        "index_skips": dict(index_skips or {}),
        "ar_without_vsd": ar_without_vsd(protocol, table.columns),
        "ar_columns": ar_column_parts(table.columns),
        "ar_note": next(iter(ar_notes(protocol, table.columns, results)), None),
        "time_per_pair_s": float(times.mean()) if times.size else None,
        "protocol": protocol.settings(),
        "protocol_notes": list(protocol.notes),
        "table": table.to_dict(),
        **(dict(extra) if extra else {}),
    }
