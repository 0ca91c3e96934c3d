"""Per-pair errors of the evaluated poses and the per-protocol summary tables.

Every number comes from `o2a_jax.metrics` (ADD family, curves, n°m-cm, MSSD / MSPD / AR,
tables) and `o2a_jax.eval.vsd`; this module only decides, per protocol and metric mode, which
errors to compute for which pair and how the tables are laid out.

Per-pair fields (all JSON-able; metres unless named otherwise):
  add_m, adds_m (ADD-S, GT -> estimate: the ADI of the AUC), adds_01d_m (the ADD(S) error of
  ADD(S)-0.1d, direction by mode), add_01d_correct (0/1), rot_deg, trans_cm,
  "<n>deg<m>cm" flags (0/1), and with AR: mssd_mm, mspd_px, vsd (10 errors, one per tau, or
  None), ar_mssd, ar_mspd, ar_vsd (per-pair mean correctness), ar (mean of the available ones);
  scored (False for a failed target, `failures`) and failure (its reason, else None).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..geometry.pose import relative_pose
from ..geometry.symmetry import is_symmetric, symmetry_transforms
from ..metrics import add as add_metrics
from ..metrics import bop, curves, degree_cm
from ..metrics.mode import MetricsMode, check_mode, max_sym_disc_step
from ..metrics.tables import Column, MetricsTable, build_table
from ..render.base import Renderer
from ..render.mesh import Mesh
from .failures import SOLVER_FAILED, FailedTarget, check_policy, counts_by_reason, failure_row
from .protocols import Protocol
from .runner import PairOutcome
from .vsd import vsd_error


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


def _image_width(outcome: PairOutcome) -> int | None:
    view = outcome.query_view
    return None if view is None else int(np.asarray(view.rgb).shape[1])


def _metric_intrinsics(outcome: PairOutcome, protocol: Protocol) -> np.ndarray:
    """Full-image K for MSPD / VSD: the reference's (official evaluator) or the query's."""
    key = "ref_K_full" if protocol.query_intrinsics == "reference" else "query_K_full"
    return np.asarray(outcome.record[key], np.float64)


def score_outcomes(
    outcomes: Sequence[PairOutcome],
    models: Mapping[int, ObjectModel],
    protocol: Protocol,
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
      renderer: renders model depth for VSD (None: VSD skipped, AR over MSSD and MSPD).
      unscorable: "failure": an invalid outcome (the solver found no pose) is a failure row
        (`failures.failure_row`, reason SOLVER_FAILED, its fallback poses kept for reference);
        "official": it is scored with its fallback pose T_ref, as the official code does.
    """
    check_mode(mode)
    check_policy(unscorable)
    results: list[dict[str, Any] | None] = [None] * len(outcomes)
    by_obj: dict[int, list[int]] = {}
    for i, o in enumerate(outcomes):
        by_obj.setdefault(int(o.meta.obj_id), []).append(i)
    missing = sorted(set(by_obj) - set(models))
    if missing:
        raise ValueError(f"models: no ObjectModel for object ids {missing}")
    thresholds = degree_cm.degree_cm_thresholds(mode)
    for obj_id, idx in by_obj.items():
        model = models[obj_id]
        group = [outcomes[i] for i in idx]
        est = np.stack([o.pred_pose for o in group])
        gt = np.stack([np.asarray(o.record["query_pose"], np.float64) for o in group])
        pts = model.points
        add_m = add_metrics.add_error(est, gt, pts, mode=mode)
        adds_m = add_metrics.adds_error(est, gt, pts, direction="gt_to_est", mode=mode)
        adds_01d_m = add_metrics.add_or_adds_error(
            est, gt, pts, symmetric=model.symmetric, mode=mode
        )
        correct_01d = curves.add_01d_correct(adds_01d_m, model.diameter_m)
        rot, trans = degree_cm.rotation_translation_errors(
            est,
            gt,
            symmetry=model.nocs_symmetry,
            mode=mode,  # type: ignore[arg-type]
        )
        deg_cm = degree_cm.degree_cm_correct(rot, trans, thresholds)
        ar_parts = _ar_parts(group, est, gt, model, protocol, mode, renderer)
        for row, (i, o) in enumerate(zip(idx, group, strict=True)):
            gt_rel = relative_pose(np.asarray(o.record["ref_pose"], np.float64), gt[row])
            res = {
                "index": o.index,
                "scene_id": o.meta.scene_id,
                "im_id": o.meta.im_id,
                "obj_id": obj_id,
                "ref_scene_id": o.meta.ref_scene_id,
                "ref_im_id": o.meta.ref_im_id,
                "sequence": o.meta.sequence,
                "valid": o.valid,
                "inlier_ratio": o.inlier_ratio,
                "num_points": o.num_points,
                "time_s": o.time_s,
                "first_batch": o.first_batch,
                "diameter_m": float(model.diameter_m),
                "symmetric": model.symmetric,
                "pred_rel_pose": o.pred_rel_pose.tolist(),
                "gt_rel_pose": gt_rel.tolist(),
                "pred_pose": est[row].tolist(),
                "gt_pose": gt[row].tolist(),
                "add_m": float(add_m[row]),
                "adds_m": float(adds_m[row]),
                "adds_01d_m": float(adds_01d_m[row]),
                "add_01d_correct": int(correct_01d[row]),
                "rot_deg": float(rot[row]),
                "trans_cm": float(trans[row]),
            }
            res.update({k: int(v[row]) for k, v in deg_cm.items()})
            if ar_parts is not None:
                res.update({k: v[row] for k, v in ar_parts.items()})
            res.update(scored=True, failure=None)
            if not o.valid and unscorable == "failure":
                target = FailedTarget(o.meta, SOLVER_FAILED, f"{o.num_points} points", o.index)
                keep = ("pred_rel_pose", "gt_rel_pose", "pred_pose", "gt_pose", "num_points",
                        "time_s", "first_batch")  # fmt: skip
                res = _failure_row(
                    target, models, protocol, mode, renderer, extra={k: res[k] for k in keep}
                )
            results[i] = res
    return [r for r in results if r is not None]


def _failure_row(target, models, protocol, mode, renderer, extra=None) -> dict[str, Any]:
    model = models.get(int(target.meta.obj_id))
    with_ar = "ar" in protocol.metrics
    fields = None
    if model is not None:
        fields = {"diameter_m": float(model.diameter_m), "symmetric": model.symmetric}
    labels = tuple(degree_cm.degree_cm_label(n, m) for n, m in degree_cm.degree_cm_thresholds(mode))
    return failure_row(
        target,
        degree_cm_fields=labels,
        with_ar=with_ar,
        with_vsd=with_ar and renderer is not None and model is not None and model.mesh is not None,
        model_fields=fields,
        extra=extra,
    )


def failure_results(
    targets: Sequence[FailedTarget],
    models: Mapping[int, ObjectModel],
    protocol: Protocol,
    *,
    mode: MetricsMode = "default",
    renderer: Renderer | None = None,
) -> list[dict[str, Any]]:
    """The results rows of targets without a pose (`failures.failure_row`): in every metric a
    failure; `models` may lack an object that only has failed targets."""
    check_mode(mode)
    return [_failure_row(t, models, protocol, mode, renderer) for t in targets]


def _ar_parts(group, est, gt, model, protocol, mode, renderer) -> dict[str, list] | None:
    """Per-pair MSSD, MSPD, VSD errors and per-pair AR parts, or None without AR."""
    if "ar" not in protocol.metrics:
        return None
    info = model.models_info if model.models_info is not None else {}
    sym, count = symmetry_transforms(info, max_sym_disc_step=max_sym_disc_step(mode))
    K = np.stack([_metric_intrinsics(o, protocol) for o in group])
    mssd = bop.mssd_error(est, gt, model.points, sym, count, mode=mode)
    mspd = bop.mspd_error(est, gt, model.points, K, sym, count, mode=mode)
    mssd_ok = bop.mssd_correct(mssd, model.diameter_m)
    # [O2A] the official evaluator renders VSD from the float16 poses it scores MSSD / MSPD with
    vsd_est, vsd_gt = (
        (bop.official_pose_m(est), bop.official_pose_m(gt)) if mode == "official" else (est, gt)
    )
    out: dict[str, list] = {"mssd_mm": [], "mspd_px": [], "vsd": [], "image_width": []}
    for key in ("ar_mssd", "ar_mspd", "ar_vsd", "ar"):
        out[key] = []
    for row, o in enumerate(group):
        width = _image_width(o)
        mspd_ok = bop.mspd_correct(
            mspd[row : row + 1], width or bop.MSPD_REFERENCE_WIDTH, mode=mode
        )[0]
        vsd = None
        if renderer is not None and model.mesh is not None and o.query_view is not None:
            vsd = vsd_error(
                renderer,
                model.mesh,
                vsd_est[row],
                vsd_gt[row],
                np.asarray(o.query_view.depth, np.float64),
                K[row],
                model.diameter_m,
            )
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


def table_columns(protocol: Protocol, mode: MetricsMode, results: Sequence[Mapping]) -> list:
    """The columns of the protocol's table (its metrics, in its order)."""
    columns: list[Column] = []
    for metric in protocol.metrics:
        if metric == "add_01d":
            columns.append(Column("ADD(S)-0.1d", "add_01d_correct"))
        elif metric == "auc_adds":
            columns.append(Column("ADD-S AUC", "adds_m", reduce=curves.vocap_auc))
        elif metric == "auc_add":
            columns.append(Column("ADD AUC", "add_m", reduce=curves.vocap_auc))
        elif metric == "nm_cm":
            for n, m in degree_cm.degree_cm_thresholds(mode):
                label = degree_cm.degree_cm_label(n, m)
                columns.append(Column(label.replace("deg", "°").replace("cm", " cm"), label))
        elif metric == "ar":
            columns.append(Column("AR", "ar"))
            columns.append(Column("AR_MSSD", "ar_mssd"))
            columns.append(Column("AR_MSPD", "ar_mspd"))
            if results and all(r.get("ar_vsd") is not None for r in results):
                columns.append(Column("AR_VSD", "ar_vsd"))
    return columns


# Column name -> paper metric key of `paper_numbers.PAPER_TABLES`.
PAPER_METRIC = {"ADD(S)-0.1d": "add_01d", "ADD-S AUC": "auc_adds", "ADD AUC": "auc_add", "AR": "ar"}


def summary_table(
    results: Sequence[Mapping[str, Any]], protocol: Protocol, mode: MetricsMode
) -> MetricsTable:
    """The per-object table with group, mean and (AUC protocols) pooled rows."""
    groups = None
    present = {int(r["obj_id"]) for r in results}
    if protocol.groups:
        groups = {g: m for g, m in protocol.groups.items() if set(m) <= present} or None
    auc = any(m.startswith("auc") for m in protocol.metrics)
    columns = table_columns(protocol, mode, results)
    notes = [AR_WITHOUT_VSD_NOTE] if ar_without_vsd(protocol, columns) else []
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
    "AR here is the mean of AR_MSSD and AR_MSPD only: VSD was not computed (no mesh or no test "
    "depth), so it is not the BOP AR (mean of VSD, MSSD and MSPD) the paper reports"
)


def ar_without_vsd(protocol: Protocol, columns: Sequence[Column]) -> bool:
    """The protocol reports AR but the table has no AR_VSD column."""
    names = {c.name for c in columns}
    return "ar" in protocol.metrics and "AR_VSD" not in names


def summarize(
    results: Sequence[Mapping[str, Any]],
    protocol: Protocol,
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
    reader left out while indexing (its targets among them are also failure rows).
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
    steady = np.asarray([r["time_s"] for r in timed if not r.get("first_batch")])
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
        "mean_time_per_pair_s": float(times.mean()) if times.size else None,
        "steady_time_per_pair_s": float(steady.mean()) if steady.size else None,
        "protocol": protocol.settings(),
        "protocol_notes": list(protocol.notes),
        "table": table.to_dict(),
        **(dict(extra) if extra else {}),
    }
