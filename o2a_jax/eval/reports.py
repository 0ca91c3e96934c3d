"""Evaluation outputs in a run directory: JSON, Markdown, BOP CSV, curves, histograms, overlays.

Files written by `write_reports(out_dir, ...)`:
  results.json        {"summary": ..., "pairs": [per-pair dicts of `scoring.score_outcomes`]}
  report.md           the paper-style table (paper numbers alongside where the paper has them),
                      the full per-object table, counts, protocol settings and the metric mode
  METHOD_DATASET-SPLIT.csv  BOP results format, named as the BOP toolkit parses it (`bop_csv_name`):
                      scene_id,im_id,obj_id,score,R,t,time (R row-major 9 numbers, t in mm, space
                      separated; time in seconds per image)
  recall_*.png        accuracy-vs-threshold curves (ADD family, rotation, translation)
  hist_*.png          error histograms
  overlays/*.png      a few query crops with the predicted (green) and GT (pink) poses, beside
                      the reference, predicted and GT ROC maps
"""

from __future__ import annotations

import csv
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..inference import drawing
from ..metrics import curves
from ..metrics.tables import MetricsTable
from .metric_registry import AR_WITHOUT_VSD
from .paper_numbers import paper_value
from .protocols import EvalProtocol
from .runner import PairOutcome
from .scoring import PAPER_METRIC, ObjectModel

RESULTS_JSON = "results.json"
REPORT_MD = "report.md"
DEFAULT_METHOD_NAME = "o2a"
BOP_DATASET_NAMES = {"linemod": "lm", "ycbv_tracking": "ycbv"}
"""Protocol name -> BOP dataset name where they differ (others: the protocol name)."""
CURVE_FILES = (
    "recall_add.png",
    "recall_add_diameter.png",
    "recall_rotation.png",
    "recall_translation.png",
)
_RECALL_LABELS = (  # (title, x label) of each CURVE_FILES chart
    ("accuracy vs ADD / ADD-S threshold (AUC range 0-10 cm)", "threshold (cm)"),
    ("accuracy vs ADD(S) threshold / diameter (ADD-0.1d at 0.1)", "threshold / diameter"),
    ("accuracy vs rotation threshold", "threshold (deg)"),
    ("accuracy vs translation threshold", "threshold (cm)"),
)
HIST_FILES = ("hist_add.png", "hist_rotation.png", "hist_translation.png")
OVERLAY_DIR = "overlays"
OVERLAY_MIN_SIDE = 192
BOP_CSV_HEADER = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")


def _json_ready(value: Any) -> Any:
    """`value` with every non-finite float replaced by None (strict JSON has no Infinity: the
    errors of a failed target are +inf in memory, null in the file)."""
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, Mapping):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_ready(v) for v in value]
    return value


def check_method_name(name: str) -> str:
    """`name` if the BOP toolkit can parse it from a results file name (it splits the name at
    `_`: the method name must be non-empty and hold no `_`); else ValueError."""
    if not name or "_" in name:
        raise ValueError(
            f"--method-name: expected a non-empty name without '_' (the BOP toolkit splits "
            f"METHOD_DATASET-SPLIT.csv at '_'), got {name!r}"
        )
    return name


def bop_csv_name(protocol: EvalProtocol, method: str = DEFAULT_METHOD_NAME) -> str:
    """The BOP results file name `METHOD_DATASET-SPLIT.csv` of `protocol` (e.g. o2a_lm-test.csv;
    T-LESS: o2a_tless-test-primesense.csv, the toolkit's split type after a second `-`)."""
    dataset = BOP_DATASET_NAMES.get(protocol.name, protocol.name)
    split = protocol.split.replace("_", "-")
    return f"{check_method_name(method)}_{dataset}-{split}.csv"


def write_results_json(path: Path, summary: Mapping[str, Any], results: Sequence[Mapping]) -> None:
    """results.json: the summary and every per-pair result (strict JSON: non-finite -> null)."""
    data = _json_ready({"summary": summary, "pairs": list(results)})
    path.write_text(json.dumps(data, indent=1, allow_nan=False) + "\n")


def write_bop_csv(path: Path, results: Sequence[Mapping[str, Any]]) -> None:
    """BOP results CSV of the predicted absolute poses (t converted m -> mm).

    The BOP toolkit requires one time per image: the per-pair times of an image (the compiled
    program's, `runner.PairOutcome.time_s`) are summed and written on each of its rows.
    score = the solver's inlier ratio. Failed targets have no estimate and no row (the BOP
    toolkit counts a missing estimate as an error).
    """
    per_image: dict[tuple[int, int], float] = {}
    for r in results:
        if r.get("time_s") is not None:
            key = (int(r["scene_id"]), int(r["im_id"]))
            per_image[key] = per_image.get(key, 0.0) + float(r["time_s"])
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(BOP_CSV_HEADER)
        for r in results:
            if not r.get("scored", True):
                continue
            pose = np.asarray(r["pred_pose"], np.float64)
            rot = " ".join(f"{v:.8f}" for v in pose[:3, :3].reshape(-1))
            trans = " ".join(f"{v:.6f}" for v in pose[:3, 3] * 1000.0)
            time_s = per_image[(int(r["scene_id"]), int(r["im_id"]))]
            writer.writerow(
                [
                    int(r["scene_id"]),
                    int(r["im_id"]),
                    int(r["obj_id"]),
                    f"{float(r['inlier_ratio']):.6f}",
                    rot,
                    trans,
                    f"{time_s:.6f}",
                ]
            )


def _reasons(counts: Mapping[str, int]) -> str:
    if not counts:
        return ""
    return ": " + ", ".join(f"{reason} {n}" for reason, n in counts.items())


def _ms(seconds: float | None) -> str:
    return "n/a" if seconds is None else f"{1000.0 * seconds:.1f} ms"


def _timing_line(summary: Mapping[str, Any]) -> str:
    """The report's timing line: the compiled program's time per pair (the BOP time of an image
    is the sum of its pairs'), then the warm-up and its compilation share, apart."""
    return (
        "- time per pair (crop excluded; model + solver, batched; the compiled program, "
        f"compilation excluded): mean {_ms(summary['time_per_pair_s'])}; BOP time of an image "
        "= the sum of its pairs' times (each pair: its batch's time / pairs in the batch); "
        f"warm-up (the first batch once more, result discarded): {_ms(summary.get('warmup_s'))}, "
        f"of which compilation {_ms(summary.get('compile_s'))} (warm-up less the timed call)"
    )


def _fmt(value: float | None) -> str:
    return "–" if value is None else f"{value:.1f}"


def _ours_label(table: MetricsTable, short: bool = False) -> str:
    """Our row's label: the metric mode is part of it, so a default-mode row beside the paper's
    (official-code) numbers says so."""
    if table.mode == "official":
        return "ours, official" if short else "o2a-jax (this run, official metrics)"
    return "ours, default" if short else "o2a-jax (this run, default metrics)"


PAPER_COMPARISON_NOTE = {
    "official": "This run uses the official rules (`--metrics-mode official`), as the paper's "
    "numbers do: the rows compare like for like.",
    "default": "This run uses the default (corrected) metrics; the paper's numbers come from the "
    "official code. The rows are not a like-for-like comparison: rerun with `--metrics-mode "
    "official` for that.",
}


def paper_layout_markdown(
    table: MetricsTable, protocol: EvalProtocol, ar_note: str | None = None
) -> str:
    """The table in the paper's layout, with the paper's One2Any numbers beside ours.

    LINEMOD: objects as columns (ours and paper rows); YCB-V: category rows + mean (ours =
    pooled AUC, as the paper's mean row), ADD-S and ADD; single-row tables: AR / ADD-0.1d, our
    AR the pooled "AR(MSSD,MSPD)" where not every object has VSD, then `ar_note` (the table's
    AR note, `scoring.ar_notes`). Protocols without a paper table get the plain per-object
    table.
    """
    key = protocol.paper_table
    if key == "linemod":
        lines = _linemod_layout(table, protocol)
    elif key in ("ycbv", "ycbv_tracking"):
        lines = _ycbv_layout(table, protocol)
    elif key in AR_LAYOUTS:
        lines = _ar_layout(table, protocol, ar_note)
    else:
        return "The paper reports no table for this protocol; see the per-object table below.\n"
    return "\n".join(lines) + "\n"


def _ours(table: MetricsTable, label: str, column: str) -> float | None:
    """Our value (%) of row `label`, column `column`; None when the row is absent or NaN."""
    try:
        row = table.row(label)
    except KeyError:
        return None
    value = row.values[[c.name for c in table.columns].index(column)]
    return None if np.isnan(value) else 100.0 * value


def _linemod_layout(table: MetricsTable, protocol: EvalProtocol) -> list[str]:
    """ADD(S)-0.1d with the objects as columns: our row, the paper's row."""
    key, col = protocol.paper_table, "ADD(S)-0.1d"
    labels = [r.label for r in table.rows] + ["mean"]
    head = "| method | " + " | ".join(labels) + " |"
    sep = "|---|" + "---:|" * len(labels)
    mine = f"| {_ours_label(table)} | " + " | ".join(_fmt(_ours(table, x, col)) for x in labels)
    paper = "| One2Any (paper) | " + " | ".join(
        _fmt(paper_value(key, "add_01d", x)) for x in labels
    )
    lines = [f"ADD(S)-0.1d recall (%), {protocol.title}", "", head, sep, mine + " |", paper + " |"]
    if len(table.rows) < len(protocol.objects):
        lines += [
            "",
            f"Our mean covers the {len(table.rows)} objects evaluated here, the "
            f"paper's all {len(protocol.objects)}.",
        ]
    return lines


def _ycbv_layout(table: MetricsTable, protocol: EvalProtocol) -> list[str]:
    """ADD-S and ADD AUC per category row (YCB-V) and the pooled mean, ours beside the paper's."""
    key = protocol.paper_table
    rows = list(protocol.groups) + ["mean"] if key == "ycbv" else ["mean"]
    lines = [
        f"AUC (%), {protocol.title}; our mean = AUC pooled over all samples",
        "",
        f"| row | ADD-S ({_ours_label(table, short=True)}) | ADD-S (paper) | "
        f"ADD ({_ours_label(table, short=True)}) | ADD (paper) |",
        "|---|---:|---:|---:|---:|",
    ]
    for label in rows:
        src = "pooled" if label == "mean" else label
        lines.append(
            f"| {label} | {_fmt(_ours(table, src, 'ADD-S AUC'))} | "
            f"{_fmt(paper_value(key, 'auc_adds', label))} | "
            f"{_fmt(_ours(table, src, 'ADD AUC'))} | {_fmt(paper_value(key, 'auc_add', label))} |"
        )
    return lines


def _ar_layout(table: MetricsTable, protocol: EvalProtocol, ar_note: str | None) -> list[str]:
    """One row each, AR (without VSD where an object lacks it) and ADD-0.1d, then `ar_note`."""
    key = protocol.paper_table
    without = _layout_ar_lacks_vsd(table)
    ar, ar_column = ("AR without VSD", AR_WITHOUT_VSD.name) if without else ("AR", "AR")
    lines = [
        f"{protocol.title}; our row = the mean over all pairs, as the paper's",
        "",
        f"| method | {ar} | ADD-0.1d |",
        "|---|---:|---:|",
        f"| {_ours_label(table)} | {_fmt(_ours(table, 'pooled', ar_column))} | "
        f"{_fmt(_ours(table, 'pooled', 'ADD(S)-0.1d'))} |",
        f"| One2Any (paper) | {_fmt(paper_value(key, 'ar', 'mean'))} | "
        f"{_fmt(paper_value(key, 'add_01d', 'mean'))} |",
    ]
    if without and ar_note:
        lines += ["", ar_note + "."]
    return lines


AR_LAYOUTS = ("real275", "tyol")
"""Paper tables of one row, AR and ADD-0.1d."""


def _layout_ar_lacks_vsd(table: MetricsTable) -> bool:
    """The AR-layout row shows "AR(MSSD,MSPD)": not every object has VSD."""
    return AR_WITHOUT_VSD.name in (c.name for c in table.columns)


def paper_quote_line(table: MetricsTable, protocol: EvalProtocol) -> str:
    """The report line naming the paper numbers the layout quotes (and, where our AR beside
    them lacks VSD, that the two AR cells are different quantities)."""
    if protocol.paper_table in AR_LAYOUTS:
        line = "Paper numbers: the One2Any row of the paper's table (AR, ADD(S)-0.1d)"
        if _layout_ar_lacks_vsd(table):
            line += (
                "; the paper's AR is the BOP mean of VSD, MSSD and MSPD, while ours beside it "
                f"is {AR_WITHOUT_VSD.name}, so the two AR cells are not the same quantity"
            )
        return line + "."
    quoted = ", ".join(c.name for c in table.columns if c.name in PAPER_METRIC)
    return f"Paper numbers: the One2Any rows of the paper's table ({quoted})."


def markdown_report(summary: Mapping[str, Any], table: MetricsTable, protocol: EvalProtocol) -> str:
    """The whole report.md text."""
    lines = [
        f"# Evaluation: {protocol.title}",
        "",
        f"- metric mode: `{summary['metrics_mode']}` ({table.to_dict()['mode_description']})",
        f"- targets: {summary['num_pairs']} (every one in the tables), scored "
        f"{summary['num_scored']}, failed {summary['num_failed']} (each an error in every "
        f"metric){_reasons(summary['failed_by_reason'])}",
        f"- unsolvable queries: {summary['num_invalid']}, "
        + (
            "scored with the official fallback pose T_ref (`--unscorable official`)"
            if summary["unscorable"] == "official"
            else "counted as failures (`--unscorable failure`)"
        ),
        _timing_line(summary),
    ]
    if summary.get("index_skips"):
        lines.append(
            "- left out while indexing the dataset (targets among them are failures above): "
            + ", ".join(f"{k} {v}" for k, v in summary["index_skips"].items())
        )
    for k in ("checkpoint", "step", "model", "batch_size", "data_root"):
        if k in summary:
            lines.append(f"- {k}: {summary[k]}")
    lines += ["", "## Protocol settings", ""]
    lines += [f"- {k}: `{v}`" for k, v in summary["protocol"].items()]
    lines += [f"- note: {n}" for n in summary["protocol_notes"]]
    lines += ["", "## Results in the paper's layout", ""]
    if protocol.paper_table is not None:
        lines += [PAPER_COMPARISON_NOTE[table.mode], ""]
    lines.append(paper_layout_markdown(table, protocol, summary.get("ar_note")))
    if protocol.paper_table is not None:
        lines += [paper_quote_line(table, protocol), ""]
    lines += ["## Per-object table", "", table.to_markdown()]
    return "\n".join(lines)


def _recall_chart(
    errors: Mapping[str, np.ndarray], thresholds: np.ndarray, title: str, xlabel: str
) -> np.ndarray:
    """A recall-vs-threshold chart (RGB uint8): one curve per {label: errors (P,)}, the errors
    in the unit of `thresholds` (T,)."""
    series = {k: (thresholds, curves.accuracy_curve(v, thresholds)) for k, v in errors.items()}
    return drawing.line_chart(series, title=title, xlabel=xlabel, ylabel="recall")


def _curve_charts(results: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    add = np.asarray([r["add_m"] for r in results])
    adds = np.asarray([r["adds_m"] for r in results])
    rel = np.asarray(
        [r["adds_01d_m"] / r["diameter_m"] if r["scored"] else np.inf for r in results]
    )
    rot = np.asarray([r["rot_deg"] for r in results])
    trans = np.asarray([r["trans_cm"] for r in results])
    recall = (  # per CURVE_FILES entry: {label: errors}, thresholds (cm, / diameter, deg, cm)
        ({"ADD": add * 100.0, "ADD-S": adds * 100.0}, np.linspace(0.0, 10.0, 201)),
        ({"ADD(S)": rel}, np.linspace(0.0, 0.5, 201)),
        ({"rotation": rot}, np.linspace(0.0, 180.0, 361)),
        ({"translation": trans}, np.linspace(0.0, 20.0, 201)),
    )
    axes = zip(CURVE_FILES, recall, _RECALL_LABELS, strict=True)
    return {
        **{name: _recall_chart(errors, x, *labels) for name, (errors, x), labels in axes},
        HIST_FILES[0]: drawing.histogram_chart(
            rel, value_range=(0.0, 1.0), title="ADD(S) / diameter", xlabel="ADD(S) / d"
        ),
        HIST_FILES[1]: drawing.histogram_chart(
            rot, value_range=(0.0, 180.0), title="rotation error", xlabel="degrees"
        ),
        HIST_FILES[2]: drawing.histogram_chart(trans, title="translation error", xlabel="cm"),
    }


def overlay_picture(outcome: PairOutcome, model: ObjectModel) -> np.ndarray:
    """[query crop + predicted/GT poses | reference ROC | predicted ROC | GT ROC] (RGB uint8)."""
    rec = outcome.record
    factor = max(1, -(-OVERLAY_MIN_SIDE // int(rec["query_rgb"].shape[0])))
    corners = drawing.box_corners(model.points.min(0), model.points.max(0))
    status = "" if outcome.valid else " INVALID"
    image, K = drawing.upscale(rec["query_rgb"], factor, rec["query_K"])
    query = drawing.pose_overlay(
        image,
        K,
        corners,
        outcome.pred_pose,
        np.asarray(rec["query_pose"], np.float64),
        label=f"obj {outcome.meta.obj_id}{status}",
    )

    def roc(values, mask, caption):
        return drawing.labelled(drawing.upscale(drawing.roc_image(values, mask), factor), caption)

    parts = [
        drawing.labelled(query, "query: pred green, GT pink"),
        roc(rec["ref_roc"], rec["ref_mask"], "reference ROC"),
    ]
    if outcome.pred_roc is not None:
        parts.append(roc(outcome.pred_roc, rec["query_mask"], "predicted ROC"))
    parts.append(roc(rec["query_roc"], rec["query_mask"], "GT ROC"))
    return drawing.hstack(parts)


def write_reports(
    out_dir: str | Path,
    *,
    summary: Mapping[str, Any],
    table: MetricsTable,
    results: Sequence[Mapping[str, Any]],
    outcomes: Sequence[PairOutcome],
    models: Mapping[int, ObjectModel],
    protocol: EvalProtocol,
    num_overlays: int = 6,
    method_name: str = DEFAULT_METHOD_NAME,
) -> dict[str, Path]:
    """Write every output file into `out_dir` (created); returns {name: path}. The BOP CSV is
    named `bop_csv_name(protocol, method_name)`."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    bop_csv = bop_csv_name(protocol, method_name)
    paths = {RESULTS_JSON: out / RESULTS_JSON, REPORT_MD: out / REPORT_MD, bop_csv: out / bop_csv}
    write_results_json(paths[RESULTS_JSON], summary, results)
    paths[REPORT_MD].write_text(markdown_report(summary, table, protocol))
    write_bop_csv(paths[bop_csv], results)
    for name, image in _curve_charts(results).items():
        paths[name] = drawing.write_png(out / name, image)
    with_roc = [o for o in outcomes if o.pred_roc is not None][:num_overlays]
    for o in with_roc:
        name = f"{OVERLAY_DIR}/pair_{o.index:06d}.png"
        paths[name] = drawing.write_png(out / name, overlay_picture(o, models[int(o.meta.obj_id)]))
    return paths
