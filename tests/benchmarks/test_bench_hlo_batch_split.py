"""benchmarks/hlo_batch_split.py: per-pair and batch-independent traffic from two HLO dumps.

Protects: each kind's bytes are split by the line through the two batches (hand-derived
numbers), a kind present at one batch only counts as zero at the other, and the script reads
two dumps' text through `tpu_compile.hlo_traffic`: a weight-sized multiply is batch
independent, an activation-sized one is all per pair.
"""

import json

import pytest
from helpers.benchmark_module import load_benchmark

bench = load_benchmark("hlo_batch_split")


def test_each_kind_is_split_by_the_line_through_the_two_batches():
    small = {"forward": (100.0, 10.0), "update": (40.0, 0.0)}
    large = {"forward": (160.0, 30.0), "update": (40.0, 0.0), "late": (6.0, 0.0)}
    rows = bench.split_by_batch(small, large, 12, 24)
    assert rows["forward"]["hbm_per_pair"] == pytest.approx(5.0)  # (160 - 100) / 12
    assert rows["forward"]["hbm_fixed"] == pytest.approx(40.0)  # 100 - 12 x 5
    assert rows["forward"]["chip_per_pair"] == pytest.approx(20 / 12)
    assert rows["forward"]["chip_fixed"] == pytest.approx(-10.0)  # 10 - 12 x 20 / 12
    assert rows["update"]["hbm_per_pair"] == 0.0 and rows["update"]["hbm_fixed"] == 40.0
    assert rows["late"]["hbm_small"] == 0.0 and rows["late"]["hbm_per_pair"] == 0.5
    with pytest.raises(ValueError, match="0 < n1 < n2"):
        bench.split_by_batch(small, large, 24, 12)


def _module(batch: int) -> str:
    """An entry computation with a weight-sized (128 x 128 f32) and an activation-sized
    (batch x 256 f32) multiply, each tagged as the update and the model forward."""
    return f"""HloModule step, entry_computation_layout={{()->()}}

ENTRY %main (w: f32[128,128], x: f32[{batch},256]) -> (f32[128,128], f32[{batch},256]) {{
  %w = f32[128,128]{{1,0}} parameter(0)
  %x = f32[{batch},256]{{1,0}} parameter(1)
  %u = f32[128,128]{{1,0}} multiply(%w, %w), metadata={{op_name="jit(step)/mul"}}
  %y = f32[{batch},256]{{1,0}} multiply(%x,%x), metadata={{op_name="shard_map/jvp(One2Any)/m"}}
  ROOT %t = (f32[128,128]{{1,0}}, f32[{batch},256]{{1,0}}) tuple(%u, %y)
}}
"""


def test_the_script_splits_two_dumps_into_weight_and_activation_traffic(tmp_path, capsys):
    for batch in (2, 6):
        (tmp_path / f"b{batch}.hlo.txt").write_text(_module(batch))
    argv = [f"{tmp_path / 'b6.hlo.txt'}:6", f"{tmp_path / 'b2.hlo.txt'}:2"]
    assert bench.main(argv) == 0
    out = capsys.readouterr().out
    rows = json.loads(out.strip().splitlines()[-1])["rows"]
    weight = 3 * 128 * 128 * 4  # two operands read, one output written
    per_pair = 3 * 256 * 4
    update = rows["update, norms, skip guard: compute"]
    forward = rows["model forward: compute"]
    assert update["hbm_fixed"] == weight and update["hbm_per_pair"] == 0.0
    assert forward["hbm_per_pair"] == per_pair and forward["hbm_fixed"] == 0.0
    assert "machine:" in out


def test_a_dump_argument_without_a_batch_is_refused(tmp_path, capsys):
    (tmp_path / "a.hlo.txt").write_text(_module(2))
    with pytest.raises(SystemExit):
        bench.main([str(tmp_path / "a.hlo.txt"), f"{tmp_path / 'a.hlo.txt'}:2"])
    assert "expected FILE:BATCH" in capsys.readouterr().err
