"""Published per-device figures of the accelerators a run may train on (the one table), and a
compiled program's per-device memory.

`DevicePeak`: dense bfloat16 matrix peak (FLOP/s), HBM (bytes) and HBM bandwidth (bytes/s) of
one JAX device (one chip on TPU v4 / v5e / v5p / v6e, one GPU). `device_peak(device_kind)`
finds the entry of a `jax.Device.device_kind` (matched case-insensitively as a whole string,
first match wins) or returns None for a kind not in the table (CPU, other GPUs, H200 NVL):
never a guessed peak. TPUs report "TPU v4", "TPU v5 lite" (v5e), "TPU v5" (v5p, some runtimes
"TPU v5p"), "TPU v6 lite" (v6e); NVIDIA GPUs the CUDA name, e.g. "NVIDIA H100 80GB HBM3".
`tpu_generation("v5e:2x2")` gives a TPU topology's entry. `cost_figures` reads a program's FLOPs
and bytes from XLA's cost analysis, `roofline` turns them into a step time on one entry. Units
are bytes throughout; the publishers' units are kept visible: Google lists HBM in GiB, NVIDIA
in GB (1e9 bytes).
Sources: Google Cloud TPU system-architecture pages; NVIDIA A100, H100, H200 and GH200
datasheets (dense figures, without sparsity).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

GIB = 1024**3
GB = 10**9


@dataclass(frozen=True)
class DevicePeak:
    """name: the generation; bf16_flops: dense bf16 peak FLOP/s per device; hbm_bytes: HBM per
    device (nominal, bytes); hbm_bytes_per_s: HBM bandwidth per device (bytes/s)."""

    name: str
    bf16_flops: float
    hbm_bytes: int
    hbm_bytes_per_s: float


TPU_GENERATIONS = {
    "v4": DevicePeak("TPU v4", 275e12, 32 * GIB, 1228e9),
    "v5e": DevicePeak("TPU v5e", 197e12, 16 * GIB, 819e9),
    "v5p": DevicePeak("TPU v5p", 459e12, 95 * GIB, 2765e9),
    "v6e": DevicePeak("TPU v6e", 918e12, 32 * GIB, 1640e9),
}

# (device_kind pattern, peak); only names known to be that part.
PEAKS: tuple[tuple[str, DevicePeak], ...] = (
    ("tpu v4", TPU_GENERATIONS["v4"]),
    ("tpu v5 lite|tpu v5e", TPU_GENERATIONS["v5e"]),
    ("tpu v5p?", TPU_GENERATIONS["v5p"]),
    ("tpu v6 lite|tpu v6e", TPU_GENERATIONS["v6e"]),
    ("nvidia h200", DevicePeak("H200", 989e12, 141 * GB, 4.8e12)),
    ("nvidia gh200 480gb", DevicePeak("GH200 96GB", 989e12, 96 * GB, 4.0e12)),
    ("nvidia gh200 144g hbm3e", DevicePeak("GH200 144GB", 989e12, 144 * GB, 4.9e12)),
    ("nvidia h100 nvl", DevicePeak("H100 NVL", 835e12, 94 * GB, 3.9e12)),
    ("nvidia h100 pcie", DevicePeak("H100 PCIe", 756e12, 80 * GB, 2.0e12)),
    ("nvidia h100 80gb hbm3", DevicePeak("H100 SXM", 989e12, 80 * GB, 3.35e12)),
    ("nvidia a100-sxm4-80gb", DevicePeak("A100 80GB SXM", 312e12, 80 * GB, 2039e9)),
    ("nvidia a100 80gb pcie", DevicePeak("A100 80GB PCIe", 312e12, 80 * GB, 1935e9)),
    ("nvidia a100-(sxm4|pcie)-40gb", DevicePeak("A100 40GB", 312e12, 40 * GB, 1555e9)),
)


def device_peak(device_kind: str) -> DevicePeak | None:
    """The entry of a device whose `device_kind` is given, or None when the kind is unknown."""
    kind = " ".join(device_kind.lower().split())
    for pattern, peak in PEAKS:
        if re.fullmatch(pattern, kind):
            return peak
    return None


def tpu_generation(topology: str) -> DevicePeak:
    """The entry of a TPU topology name such as "v5e:2x2" or "v4:2x2x1"."""
    generation = topology.split(":")[0].lower()
    if generation not in TPU_GENERATIONS:
        known = sorted(TPU_GENERATIONS)
        raise ValueError(f"topology {topology!r}: unknown TPU generation, known {known}")
    return TPU_GENERATIONS[generation]


def device_memory_bytes(device, peak: DevicePeak | None) -> tuple[int | None, str]:
    """(bytes one device can allocate, where the figure comes from): the runtime's
    `memory_stats()["bytes_limit"]` where it reports one (exact, any kind), else the table's
    nominal HBM, else (None, "unknown")."""
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    if stats and stats.get("bytes_limit"):
        return int(stats["bytes_limit"]), "allocator limit"
    if peak is not None:
        return peak.hbm_bytes, "nominal HBM"
    return None, "unknown"


def memory_figures(compiled) -> dict[str, int]:
    """Per-device argument / output / alias / temporary bytes of a compiled program and its
    peak: donated arguments alias outputs, so peak = arguments + temporaries + outputs not
    aliased. Any backend's compiled executable."""
    mem = compiled.memory_analysis()
    out = {
        "argument_bytes": int(mem.argument_size_in_bytes),
        "output_bytes": int(mem.output_size_in_bytes),
        "alias_bytes": int(mem.alias_size_in_bytes),
        "temp_bytes": int(mem.temp_size_in_bytes),
    }
    out["peak_bytes"] = (
        out["argument_bytes"] + out["temp_bytes"] + out["output_bytes"] - out["alias_bytes"]
    )
    return out


def cost_figures(program) -> tuple[float, float]:
    """(FLOPs, bytes accessed) of XLA's `program.cost_analysis()` (a lowered or compiled
    program; some jax versions wrap the one program's dict in a list), NaN for a figure XLA
    does not report."""
    cost = program.cost_analysis()
    cost = (cost[0] if isinstance(cost, list | tuple) else cost) or {}
    return float(cost.get("flops", math.nan)), float(cost.get("bytes accessed", math.nan))


def roofline(
    flops: float, traffic_bytes: float, peak: DevicePeak, pairs: int, peak_bytes: int,
    capacity_bytes: int,
) -> dict[str, float | bool]:  # fmt: skip
    """A step's roofline on one device of `peak`: FLOP-bound and memory-bound seconds, their
    max (`roofline_seconds`), `pairs` per step over that time, and its memory peak
    (`peak_bytes`) in GiB and whether it fits in `capacity_bytes`."""
    flop_s, memory_s = flops / peak.bf16_flops, traffic_bytes / peak.hbm_bytes_per_s
    step_s = max(flop_s, memory_s)
    return {
        "flop_seconds": flop_s,
        "memory_seconds": memory_s,
        "roofline_seconds": step_s,
        "pairs_per_s": pairs / step_s if step_s > 0 else math.nan,
        "peak_gib": peak_bytes / GIB,
        "fits": peak_bytes <= capacity_bytes,
    }
