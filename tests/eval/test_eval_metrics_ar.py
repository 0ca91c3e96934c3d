"""AR per object from the parts that object has: "AR" (VSD, MSSD, MSPD) only for objects with
VSD, "AR(MSSD,MSPD)" for the others, never one label over a mix; results.json names the parts
of each AR column."""

import numpy as np
import pytest

from o2a_jax.eval import reports, scoring
from o2a_jax.eval.failures import FailedTarget
from o2a_jax.eval.protocols import get_protocol
from o2a_jax.eval.runner import PairMeta
from o2a_jax.eval.vsd import vsd_renderer
from o2a_jax.metrics.tables import Column, build_table
from o2a_jax.render import Mesh

PROTOCOL = get_protocol("real275")
FLAGS = ("5deg5cm", "10deg5cm", "15deg5cm", "10deg10cm")


def row(obj_id, mssd, mspd, vsd):
    """A scored results row with the AR parts given (vsd None: not computed)."""
    parts = [mssd, mspd] + ([] if vsd is None else [vsd])
    return {
        "obj_id": obj_id, "scored": True, "valid": True, "time_s": 0.1, "failure": None,
        "add_01d_correct": 1, **dict.fromkeys(FLAGS, 1),
        "ar_mssd": mssd, "ar_mspd": mspd, "ar_vsd": vsd, "ar": float(np.mean(parts)),
    }  # fmt: skip


def values(table, label):
    return {r["label"]: r["values"] for r in table.to_dict()["rows"] + table.to_dict()["summary"]}[
        label
    ]


MIXED = [
    row(1, 0.6, 0.4, 0.8),  # object 1 has a mesh: three parts
    row(1, 0.2, 0.4, 0.3),
    row(2, 0.5, 0.1, None),  # object 2 has none: two parts
    row(2, 0.7, 0.3, None),
]


def test_a_mixed_table_gives_each_object_the_ar_of_its_own_parts():
    table = scoring.summary_table(MIXED, PROTOCOL, "default")
    names = [c.name for c in table.columns]
    assert names[:5] == ["AR", "AR(MSSD,MSPD)", "AR_MSSD", "AR_MSPD", "AR_VSD"]
    one, two = values(table, PROTOCOL.object_name(1)), values(table, PROTOCOL.object_name(2))
    assert one["AR"] == pytest.approx(np.mean([(0.6 + 0.4 + 0.8) / 3, (0.2 + 0.4 + 0.3) / 3]))
    assert one["AR(MSSD,MSPD)"] == pytest.approx(np.mean([0.5, 0.3]))
    assert one["AR_VSD"] == pytest.approx(0.55)
    assert two["AR"] is None and two["AR_VSD"] is None  # no three-part AR for object 2
    assert two["AR(MSSD,MSPD)"] == pytest.approx(np.mean([0.3, 0.5]))
    for label in ("mean", "pooled"):  # a mean over object 1 alone would be a subset: none
        assert values(table, label)["AR"] is None and values(table, label)["AR_VSD"] is None
    assert values(table, "mean")["AR(MSSD,MSPD)"] == pytest.approx(np.mean([0.4, 0.4]))
    assert table.notes[0] == scoring.ar_mixed_note(1, 2)
    assert f"| {PROTOCOL.object_name(2)} | 2 | - | 40.0 |" in table.to_markdown()
    summary = scoring.summarize(MIXED, PROTOCOL, "default")
    assert summary["ar_without_vsd"] is False  # object 1's AR column includes VSD
    assert summary["ar_columns"] == {
        "AR": ["vsd", "mssd", "mspd"],
        "AR(MSSD,MSPD)": ["mssd", "mspd"],
    }
    assert summary["ar_note"] == scoring.ar_mixed_note(1, 2)
    layout = reports.paper_layout_markdown(table, PROTOCOL, summary["ar_note"])
    assert "| method | AR without VSD | ADD-0.1d |" in layout
    assert layout.endswith(scoring.ar_mixed_note(1, 2) + ".\n")
    report = reports.markdown_report(summary, table, PROTOCOL)
    assert scoring.ar_mixed_note(1, 2) + "." in report
    assert (
        "Paper numbers: the One2Any row of the paper's table (AR, ADD(S)-0.1d); the paper's AR "
        "is the BOP mean of VSD, MSSD and MSPD, while ours beside it is AR(MSSD,MSPD), so the "
        "two AR cells are not the same quantity." in report
    )


def test_every_object_with_vsd_gives_the_bop_ar_and_none_the_two_part_label():
    full = [r for r in MIXED if r["obj_id"] == 1]
    table = scoring.summary_table(full, PROTOCOL, "default")
    assert [c.name for c in table.columns][:4] == ["AR", "AR_MSSD", "AR_MSPD", "AR_VSD"]
    assert values(table, "mean")["AR"] == pytest.approx(np.mean([0.6, 0.3]))
    assert table.notes == (
        "pooled = the mean over all pairs (the paper's mean for this benchmark)",
    )
    summary = scoring.summarize(full, PROTOCOL, "default")
    assert summary["ar_columns"] == {"AR": ["vsd", "mssd", "mspd"]}
    assert summary["ar_without_vsd"] is False and summary["ar_note"] is None
    report = reports.markdown_report(summary, table, PROTOCOL)
    assert "Paper numbers: the One2Any row of the paper's table (AR, ADD(S)-0.1d).\n" in report
    none = [r for r in MIXED if r["obj_id"] == 2]
    table = scoring.summary_table(none, PROTOCOL, "default")
    names = [c.name for c in table.columns]
    assert "AR" not in names and "AR_VSD" not in names and names[0] == "AR(MSSD,MSPD)"
    assert table.notes[0] == scoring.AR_WITHOUT_VSD_NOTE
    summary = scoring.summarize(none, PROTOCOL, "default")
    assert summary["ar_columns"] == {"AR(MSSD,MSPD)": ["mssd", "mspd"]}
    assert summary["ar_without_vsd"] is True
    assert summary["ar_note"] == scoring.AR_WITHOUT_VSD_NOTE


def test_a_failed_target_without_a_model_leaves_the_other_objects_their_bop_ar():
    """The issue's case: one failed target whose object has no model used to turn the whole
    table into "AR without VSD"; now only that object lacks the three-part AR."""
    full = [r for r in MIXED if r["obj_id"] == 1]
    mesh = Mesh(np.eye(3) * 0.05, np.array([[0, 1, 2]]))
    models = {1: scoring.ObjectModel(obj_id=1, points=mesh.vertices, diameter_m=0.07, mesh=mesh)}
    targets = [
        FailedTarget(PairMeta(obj_id=9), "image_unreadable", "rgb/000001.png", 7),  # no model
        FailedTarget(PairMeta(obj_id=1), "image_unreadable", "rgb/000002.png", 8),  # a mesh
    ]
    failed = scoring.failure_results(targets, models, PROTOCOL, renderer=vsd_renderer())
    assert failed[0]["ar_vsd"] is None and failed[0]["ar"] == 0.0
    assert failed[1]["ar_vsd"] == 0.0 and failed[1]["ar"] == 0.0  # VSD counted: a miss
    table = scoring.summary_table(full + failed, PROTOCOL, "default")
    one = values(table, PROTOCOL.object_name(1))
    assert one["AR"] == pytest.approx(np.mean([0.6, 0.3, 0.0]))  # its failure has all 3 parts
    assert one["AR_VSD"] == pytest.approx(np.mean([0.8, 0.3, 0.0]))
    nine = values(table, PROTOCOL.object_name(9))
    assert nine["AR"] is None and nine["AR(MSSD,MSPD)"] == 0.0
    mean_two_part = np.mean([np.mean([0.5, 0.3, 0.0]), 0.0])
    assert values(table, "mean")["AR(MSSD,MSPD)"] == pytest.approx(mean_two_part)


def test_an_optional_column_has_no_entry_where_a_pair_lacks_it_and_a_required_one_refuses():
    records = [{"obj_id": 1, "a": 0.5, "b": None}, {"obj_id": 2, "a": 0.25, "b": 1.0}]
    both = Column("A+B", parts=("a", "b"), optional=True)
    table = build_table(records, [Column("A", "a"), both], mode="default", pooled=True)
    assert np.isnan(table.row("1").values[1]) and table.row("2").values[1] == 0.625
    assert np.isnan(table.row("mean").values[1]) and np.isnan(table.row("pooled").values[1])
    assert table.row("mean").values[0] == 0.375
    with pytest.raises(ValueError, match="field 'b' of column 'B' is None"):
        build_table(records, [Column("B", "b")], mode="default")
    with pytest.raises(ValueError, match="distinct names"):
        build_table(records, [Column("A", "a"), Column("A", "b")], mode="default")
