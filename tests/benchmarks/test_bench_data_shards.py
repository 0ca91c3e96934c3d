"""benchmarks/bench_data_shards.py's TPU-demand arithmetic, against hand-derived numbers.

The benchmark is a script, not package code: loaded by `benchmark_module.load_benchmark`.
"""

import pytest
from helpers.benchmark_module import load_benchmark

bench = load_benchmark("bench_data_shards")


def test_measured_sd15_v5e_step_at_the_roofline_and_at_40_percent():
    """12 pairs / 0.214 s = 56.07 pairs/s/chip; x 8 = 448.6; x 0.05 s = 22.43 -> 23 cores.
    At 40 %: 22.43 pairs/s/chip; x 8 = 179.4; x 0.05 s = 8.97 -> 9 cores."""
    roof, part = bench.tpu_demand(
        step_ms=214, pairs_per_chip=12, chips_per_host=8, roofline_fraction=0.4,
        cpu_s_per_pair=0.05,
    )  # fmt: skip
    assert roof["pairs_per_s_per_chip"] == pytest.approx(56.0748, abs=1e-4)
    assert roof["pairs_per_s_per_host"] == pytest.approx(448.598, abs=1e-3)
    assert roof["host_cores"] == 23
    assert part["fraction"] == 0.4
    assert part["pairs_per_s_per_chip"] == pytest.approx(22.4299, abs=1e-4)
    assert part["pairs_per_s_per_host"] == pytest.approx(179.439, abs=1e-3)
    assert part["host_cores"] == 9


def test_56_pairs_per_chip_times_8_chips_at_50_ms_a_pair_is_23_cores():
    """56 x 8 = 448 pairs/s; x 0.05 s = 22.4 -> 23."""
    roof, _ = bench.tpu_demand(
        step_ms=12 / 56 * 1e3, pairs_per_chip=12, chips_per_host=8, roofline_fraction=0.4,
        cpu_s_per_pair=0.05,
    )  # fmt: skip
    assert roof["pairs_per_s_per_host"] == pytest.approx(448.0)
    assert roof["host_cores"] == 23


def test_an_exact_core_count_is_not_rounded_up_by_float_error():
    """10 pairs per 1 s step x 10 chips = 100 pairs/s; x 0.07 s = 7 (a float 7.000000000000001)."""
    roof, part = bench.tpu_demand(
        step_ms=1000, pairs_per_chip=10, chips_per_host=10, roofline_fraction=0.5,
        cpu_s_per_pair=0.07,
    )  # fmt: skip
    assert 100 * 0.07 > 7  # the float product the rounding guards against
    assert roof["host_cores"] == 7
    assert part["pairs_per_s_per_host"] == pytest.approx(50.0)
    assert part["host_cores"] == 4  # 3.5 -> 4


@pytest.mark.parametrize(
    "kwargs",
    [{"step_ms": 0}, {"pairs_per_chip": 0}, {"chips_per_host": 0}, {"roofline_fraction": 0},
     {"roofline_fraction": 1.5}, {"cpu_s_per_pair": -1}],
)  # fmt: skip
def test_invalid_inputs_raise(kwargs):
    args = dict(step_ms=214, pairs_per_chip=12, chips_per_host=8, roofline_fraction=0.4,
                cpu_s_per_pair=0.05)  # fmt: skip
    with pytest.raises(ValueError, match="tpu_demand"):
        bench.tpu_demand(**{**args, **kwargs})
