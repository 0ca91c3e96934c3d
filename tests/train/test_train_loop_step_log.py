"""The step log: step time, pairs/s, compiled TFLOP/s per device and HFU from the compiled step.

The figures must come from the program the loop compiled (`cost_analysis` FLOPs, per device,
and `memory_analysis` bytes), and HFU from the device kind's entry in o2a_jax.hardware.
"""

from __future__ import annotations

import json
import logging
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.array_source import ArraySource
from helpers.fake_model import FakeOne2Any
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from configs.tiny import get_config
from o2a_jax import hardware
from o2a_jax.config import apply_overrides
from o2a_jax.train import loop as loop_module
from o2a_jax.train import step_cost
from o2a_jax.train.loop import train
from o2a_jax.train.step_cost import StepCost, format_hfu

GIB = 1024**3


def _run(tmp_path, monkeypatch, caplog):
    """Train 4 steps (log every 2); returns (the compiled step, metrics.jsonl rows)."""
    cfg = apply_overrides(
        get_config(),
        ["train.steps=4", "train.log_every=2", "data.prefetch=0", "train.warmup_steps=0"],
    )
    seen = {}
    real = loop_module.compile_step

    def compile_step(*args):
        seen["compiled"], seconds = real(*args)
        return seen["compiled"], seconds

    monkeypatch.setattr(loop_module, "compile_step", compile_step)
    with caplog.at_level(logging.INFO, logger="o2a_jax.train.loop"):
        train(cfg, tmp_path / "run", source=ArraySource(cfg), model=FakeOne2Any())
    rows = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    return seen["compiled"], rows


def test_log_figures_are_the_compiled_programs_and_hfu_is_na_on_cpu(tmp_path, monkeypatch, caplog):
    compiled, rows = _run(tmp_path, monkeypatch, caplog)
    flops = compiled.cost_analysis()["flops"]
    mem = compiled.memory_analysis()
    assert flops > 0 and [r["step"] for r in rows] == [2, 4]
    for row in rows:
        assert row["pairs_per_sec"] == pytest.approx(8 / row["step_seconds"], rel=1e-9)
        want = flops / row["step_seconds"] / 1e12
        assert row["compiled_tflops_per_device"] == pytest.approx(want, rel=1e-9)
        assert "hfu" not in row  # no peak for a CPU device
    peak = mem.argument_size_in_bytes + mem.temp_size_in_bytes
    peak += mem.output_size_in_bytes - mem.alias_size_in_bytes
    start = [m for m in caplog.messages if m.startswith("compiled train step per device")]
    assert len(start) == 1
    assert f"{flops / 1e9:.3f} GFLOP" in start[0] and f"peak {peak / GIB:.3f} GiB" in start[0]
    # one batch per device: the tiny config's 8 pairs of float32 fields over the devices
    pair = ArraySource(get_config())[0]
    want = 8 * sum(np.asarray(v, np.float32).nbytes for v in pair.values()) / jax.device_count()
    assert f"one prefetched batch {want / GIB:.4f} GiB" in start[0]
    lines = [m for m in caplog.messages if m.startswith("step ")]
    assert len(lines) == 2 and all("HFU n/a (incl. remat, of bf16 peak)" in m for m in lines)


def test_hfu_is_the_compiled_flops_over_the_device_peak(tmp_path, monkeypatch, caplog):
    fake = hardware.DevicePeak("test chip", 2e9, 4 * GIB, 1e9)  # 2 GFLOP/s: HFU is visible
    monkeypatch.setattr(step_cost, "device_peak", lambda kind: fake if kind == "cpu" else None)
    compiled, rows = _run(tmp_path, monkeypatch, caplog)
    flops = compiled.cost_analysis()["flops"]
    for row in rows:
        assert row["hfu"] == pytest.approx(flops / row["step_seconds"] / 2e9, rel=1e-9)
    start = next(m for m in caplog.messages if m.startswith("compiled train step"))
    assert "of 4.0 GiB (nominal HBM)" in start and "(test chip, 0 TFLOP/s bf16 dense)" in start
    last = [m for m in caplog.messages if m.startswith("step 4/4")][0]
    assert f"HFU {100 * rows[-1]['hfu']:.1f}% (incl. remat, of bf16 peak)" in last


def test_cost_analysis_flops_are_per_device():
    # the rule StepCost relies on: an SPMD program's FLOP count is one device's share
    def f(x, w):
        return jnp.tanh(x @ w).sum()

    counts = {}
    for n in (1, 8):
        mesh = jax.make_mesh((n,), ("d",), devices=jax.devices()[:n])
        x = jax.ShapeDtypeStruct((64, 128), jnp.float32, sharding=NamedSharding(mesh, P("d")))
        w = jax.ShapeDtypeStruct((128, 128), jnp.float32, sharding=NamedSharding(mesh, P()))
        counts[n] = jax.jit(f).lower(x, w).compile().cost_analysis()["flops"]
    matmul = 2 * 64 * 128 * 128
    assert counts[1] == pytest.approx(matmul, rel=0.05)
    assert counts[8] == pytest.approx(matmul / 8, rel=0.05)


@pytest.mark.parametrize(
    "kind, name",
    [
        ("TPU v4", "TPU v4"),
        ("TPU v5 lite", "TPU v5e"),
        ("TPU v5", "TPU v5p"),
        ("TPU v5p", "TPU v5p"),
        ("TPU v6 lite", "TPU v6e"),
        ("NVIDIA A100-SXM4-40GB", "A100 40GB"),
        ("NVIDIA A100-PCIE-40GB", "A100 40GB"),
        ("NVIDIA A100-SXM4-80GB", "A100 80GB SXM"),
        ("NVIDIA A100 80GB PCIe", "A100 80GB PCIe"),
        ("NVIDIA H100 80GB HBM3", "H100 SXM"),
        ("NVIDIA H100 PCIe", "H100 PCIe"),
        ("NVIDIA H100 NVL", "H100 NVL"),
        ("NVIDIA H200", "H200"),
        ("NVIDIA GH200 480GB", "GH200 96GB"),
        ("NVIDIA GH200 144G HBM3e", "GH200 144GB"),
    ],
)
def test_device_kinds_map_to_their_generation(kind, name):
    assert hardware.device_peak(kind).name == name


@pytest.mark.parametrize(
    "kind", ["cpu", "TPU v3", "TPU v4 lite", "NVIDIA L4", "Tesla V100", "NVIDIA H200 NVL"]
)
def test_unknown_device_kinds_have_no_peak(kind):
    assert hardware.device_peak(kind) is None


def test_table_units_are_bytes_and_tpu_topologies_find_their_generation():
    # published: H100 SXM 80 GB at 3.35 TB/s (NVIDIA, decimal); TPU v5e 16 GiB (Google)
    h100 = hardware.device_peak("NVIDIA H100 80GB HBM3")
    assert h100.hbm_bytes == 80_000_000_000 and h100.hbm_bytes_per_s == 3.35e12
    v5e = hardware.tpu_generation("v5e:2x2")
    assert v5e is hardware.device_peak("TPU v5 lite")
    assert v5e.hbm_bytes == 16 * 2**30 and v5e.bf16_flops == 197e12
    with pytest.raises(ValueError, match="'v3:2x2': unknown TPU generation"):
        hardware.tpu_generation("v3:2x2")


class _Device:
    def __init__(self, stats):
        self._stats = stats

    def memory_stats(self):
        return self._stats


def test_device_memory_is_the_allocator_limit_where_reported_else_the_table():
    h100 = hardware.device_peak("NVIDIA H100 80GB HBM3")
    limit = {"bytes_limit": 79_000_000_000, "bytes_in_use": 5}
    assert hardware.device_memory_bytes(_Device(limit), h100) == (79e9, "allocator limit")
    assert hardware.device_memory_bytes(_Device(limit), None) == (79e9, "allocator limit")
    assert hardware.device_memory_bytes(_Device(None), h100) == (80e9, "nominal HBM")
    assert hardware.device_memory_bytes(_Device({}), None) == (None, "unknown")


def test_throughput_and_hfu_from_a_known_peak():
    h100 = hardware.device_peak("NVIDIA H100 80GB HBM3")
    cost = StepCost(4.0e12, {}, "NVIDIA H100 80GB HBM3", h100)
    figures = cost.throughput(0.5)  # 8 TFLOP/s of 989
    assert figures["compiled_tflops_per_device"] == pytest.approx(8.0)
    assert figures["hfu"] == pytest.approx(8e12 / 989e12)
    assert format_hfu(figures["hfu"]) == "0.8%"
    cpu = StepCost(4.0e12, {}, "cpu", None).throughput(0.5)
    assert cpu["hfu"] is None and format_hfu(cpu["hfu"]) == "n/a"


def test_the_loop_imports_nothing_from_tpu_compile():
    # layering: the step log's figures come from o2a_jax.hardware, not the compile-only tool
    code = "import sys, o2a_jax.train.loop; print('o2a_jax.tpu_compile' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
