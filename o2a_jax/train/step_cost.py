"""What the compiled train step costs per device, and the log's throughput figures from it.

`StepCost.of(compiled, device)` reads the program the loop compiled: its FLOPs from
`compiled.cost_analysis()` (XLA's count for one device's SPMD program: per device) and its
per-device memory (`hardware.memory_figures`), beside the device's entry in o2a_jax.hardware.
`throughput(step_seconds)` turns a measured step time into compiled TFLOP/s per device and
HFU: the compiled FLOPs (which include the forward recomputed under remat, so up to ~1/3 more
than the model's) over the dense bf16 peak, whatever the run's dtype (a float32 run cannot
reach it). Where the device kind has no entry (CPU) HFU is None and the log says "n/a".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from o2a_jax.hardware import (
    GIB,
    DevicePeak,
    cost_figures,
    device_memory_bytes,
    device_peak,
    memory_figures,
)


@dataclass(frozen=True)
class StepCost:
    """flops_per_device: FLOPs of one step on one device (NaN when XLA reports none);
    memory: per-device bytes (argument / output / alias / temp / peak); device_kind and its
    peak (None when unknown); device_bytes: what one device can allocate (None: unknown) and
    device_bytes_source (where that figure comes from)."""

    flops_per_device: float
    memory: dict[str, int]
    device_kind: str
    peak: DevicePeak | None
    device_bytes: int | None = None
    device_bytes_source: str = "unknown"

    @classmethod
    def of(cls, compiled, device) -> StepCost:
        flops, _ = cost_figures(compiled)
        kind = device.device_kind
        peak = device_peak(kind)
        device_bytes, source = device_memory_bytes(device, peak)
        return cls(flops, memory_figures(compiled), kind, peak, device_bytes, source)

    def throughput(self, step_seconds: float) -> dict[str, float | None]:
        """{"compiled_tflops_per_device", "hfu"} at `step_seconds` per step (hfu None: no
        peak)."""
        flops_per_s = self.flops_per_device / step_seconds if step_seconds > 0 else math.nan
        hfu = flops_per_s / self.peak.bf16_flops if self.peak is not None else None
        return {"compiled_tflops_per_device": flops_per_s / 1e12, "hfu": hfu}

    def memory_line(self, batch_bytes: int) -> str:
        """One log line: the step's per-device memory beside the device's, and the bytes of one
        batch per device (`batch_bytes`; the prefetched batches are not in the peak)."""
        m = self.memory
        line = (
            f"compiled train step per device: {self.flops_per_device / 1e9:.3f} GFLOP, arguments "
            f"{m['argument_bytes'] / GIB:.3f} GiB, temporaries {m['temp_bytes'] / GIB:.3f} GiB, "
            f"peak {m['peak_bytes'] / GIB:.3f} GiB"
        )
        if self.device_bytes is not None:
            line += f" of {self.device_bytes / GIB:.1f} GiB ({self.device_bytes_source})"
        line += f"; one prefetched batch {batch_bytes / GIB:.4f} GiB"
        if self.peak is None:
            return f"{line} (device '{self.device_kind}': peak FLOP/s not known, HFU n/a)"
        return f"{line} ({self.peak.name}, {self.peak.bf16_flops / 1e12:.0f} TFLOP/s bf16 dense)"


def format_hfu(hfu: float | None) -> str:
    """HFU as a percentage for the log line, "n/a" without a known peak."""
    return "n/a" if hfu is None else f"{100 * hfu:.1f}%"
