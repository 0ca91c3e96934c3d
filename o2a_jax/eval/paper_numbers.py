"""One2Any's published numbers (CVPR 2025, `one2any_paper.tex`), quoted beside our results.

Values are percentages as printed in the paper's tables (One2Any rows only). Keys are the row
labels used by `reports.py`: object names for LINEMOD, category names and "mean" for YCB-V,
"mean" for the single-row tables.
"""

from __future__ import annotations

PAPER_TABLES: dict[str, dict[str, dict[str, float]]] = {
    # Table "LINEMOD with large view variations": ADD(S)-0.1d recall, first view as reference.
    "linemod": {
        "add_01d": {
            "ape": 33.1, "benchvise": 15.7, "camera": 72.7, "can": 37.0, "cat": 66.2,
            "driller": 68.2, "duck": 35.8, "eggbox": 100.0, "glue": 99.9, "holepuncher": 42.0,
            "iron": 28.2, "lamp": 31.9, "phone": 53.2, "mean": 52.6,
        },
    },
    # Table "occluded YCB-Video": ADD-S AUC and ADD AUC per category group and mean.
    "ycbv": {
        "auc_adds": {
            "can": 94.4, "box": 95.1, "bottles": 93.0, "blocks": 94.1, "others": 94.6,
            "mean": 93.7,
        },
        "auc_add": {
            "can": 84.9, "box": 90.2, "bottles": 81.9, "blocks": 80.9, "others": 84.4,
            "mean": 84.4,
        },
    },
    # Table "pose tracking on YCB-Video": averages over all objects.
    "ycbv_tracking": {"auc_adds": {"mean": 93.8}, "auc_add": {"mean": 84.8}},
    # Table "Real275 and Toyota-Light": 2000 Oryon pairs each.
    "real275": {"ar": {"mean": 54.9}, "add_01d": {"mean": 41.0}},
    "tyol": {"ar": {"mean": 42.0}, "add_01d": {"mean": 34.6}},
}  # fmt: skip


def paper_value(table: str | None, metric: str, row: str) -> float | None:
    """The paper's number for (table, metric, row), or None when the paper does not give one."""
    if table is None:
        return None
    return PAPER_TABLES.get(table, {}).get(metric, {}).get(row)
