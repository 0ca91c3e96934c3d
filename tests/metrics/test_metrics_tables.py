"""Per-object tables from per-pair records: values, summary rows, Markdown and the mode."""

import numpy as np
import pytest

from o2a_jax.metrics.curves import vocap_auc
from o2a_jax.metrics.tables import Column, MetricsTable, TableRow, build_table


@pytest.fixture
def records():
    rng = np.random.default_rng(0)
    out = []
    for obj, n in ((5, 6), (1, 4), (9, 3)):
        for _ in range(n):
            out.append(
                {"obj_id": obj, "add": rng.uniform(0, 0.12), "ok": float(rng.uniform() < 0.6)}
            )
    return out


COLUMNS = (Column("ADD AUC", "add", reduce=vocap_auc), Column("ADD-0.1d", "ok"))


def test_per_object_mean_group_and_pooled_rows(records):
    table = build_table(
        records,
        COLUMNS,
        mode="default",
        labels={1: "ape", 5: "can"},
        groups={"pair": [1, 5]},
        pooled=True,
    )
    assert [r.label for r in table.rows] == ["ape", "can", "9"]
    per_object = {}
    for obj in (1, 5, 9):
        adds = [r["add"] for r in records if r["obj_id"] == obj]
        oks = [r["ok"] for r in records if r["obj_id"] == obj]
        per_object[obj] = (vocap_auc(adds), float(np.mean(oks)))
    assert table.row("ape").values == pytest.approx(per_object[1])
    assert table.row("ape").count == 4
    assert table.row("9").values == pytest.approx(per_object[9])
    mean = np.mean([per_object[o] for o in (1, 5, 9)], axis=0)
    assert table.row("mean").values == pytest.approx(tuple(mean))
    assert table.row("mean").count == 13
    pair = np.mean([per_object[o] for o in (1, 5)], axis=0)
    assert table.row("pair").values == pytest.approx(tuple(pair))
    pooled = (vocap_auc([r["add"] for r in records]), np.mean([r["ok"] for r in records]))
    assert table.row("pooled").values == pytest.approx(pooled)
    assert [r.label for r in table.summary] == ["pair", "mean", "pooled"]


def test_markdown_states_the_mode_and_scaled_values(records):
    table = build_table(records, COLUMNS, mode="official", title="LM", notes=("step 0.05",))
    md = table.to_markdown()
    assert "Metric mode: `official`" in md
    assert "[O2A]" in md and "- step 0.05" in md and "### LM" in md
    assert "| object | pairs | ADD AUC | ADD-0.1d |" in md
    ape = table.row("1")
    assert f"| 1 | 4 | {100 * ape.values[0]:.1f} | {100 * ape.values[1]:.1f} |" in md
    assert "| **mean** | 13 |" in md
    default_md = build_table(records, COLUMNS, mode="default").to_markdown()
    assert "Metric mode: `default`" in default_md and "[DEF]" in default_md
    as_dict = table.to_dict()
    assert as_dict["mode"] == "official"
    assert as_dict["summary"][0]["values"]["ADD-0.1d"] == pytest.approx(table.row("mean").values[1])


def test_bad_input_raises(records):
    with pytest.raises(ValueError, match="mode"):
        build_table(records, COLUMNS, mode="paper")
    with pytest.raises(ValueError, match="records"):
        build_table([], COLUMNS, mode="default")
    with pytest.raises(ValueError, match="'add'"):
        build_table([{"obj_id": 1, "ok": 1.0}], COLUMNS, mode="default")
    with pytest.raises(ValueError, match="obj_id"):
        build_table([{"add": 0.1, "ok": 1.0}], COLUMNS, mode="default")
    with pytest.raises(ValueError, match="groups"):
        build_table(records, COLUMNS, mode="default", groups={"g": [1, 42]})


def test_nan_is_a_blank_only_in_an_optional_column():
    records = [{"obj_id": 1, "a": 0.5, "b": None}, {"obj_id": 2, "a": float("nan"), "b": 1.0}]
    with pytest.raises(ValueError, match=r"records\[1\]: field 'a' of column 'A' is NaN"):
        build_table(records, [Column("A", "a")], mode="default")
    # a NaN value is no missing value, even in an optional column (None is)
    with pytest.raises(ValueError, match=r"records\[1\]: field 'a' of column 'A' is NaN"):
        build_table(records, [Column("A", "a", optional=True)], mode="default")
    with pytest.raises(ValueError, match="column 'N': .* gave NaN over 1 values"):
        build_table(records[:1], [Column("N", "a", reduce=lambda v: float("nan"))], mode="default")
    # a table built by hand with a NaN entry: blank where optional, refused elsewhere
    row = TableRow("1", 1, (float("nan"), float("nan")))
    table = MetricsTable("", "default", (Column("O", "a", optional=True), Column("R", "a")),
                         (row,), ())  # fmt: skip
    with pytest.raises(ValueError, match="row '1': column 'R' \\(not optional\\) has a NaN"):
        table.to_dict()
    with pytest.raises(ValueError, match="row '1': column 'R' \\(not optional\\) has a NaN"):
        table.to_markdown()
    blank = TableRow("1", 1, (float("nan"),))
    optional_only = MetricsTable("", "default", (Column("O", "a", optional=True),), (blank,), ())
    assert optional_only.to_dict()["rows"][0]["values"] == {"O": None}
    assert "| 1 | 1 | - |" in optional_only.to_markdown()


def test_a_column_takes_a_field_or_parts_not_both():
    assert Column("AB", parts=("a", "b")).field == ""
    with pytest.raises(ValueError, match="Column 'AB': expected a field or parts"):
        Column("AB", "ab", parts=("a", "b"))
    with pytest.raises(ValueError, match="Column 'X': expected a field or parts"):
        Column("X")
