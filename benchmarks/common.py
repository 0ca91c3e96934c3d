"""What every benchmark reports about the machine it ran on, under one key schema.

`machine(**extra)` -> {"platform", "cpu_model", "cpu_count", "python", "numpy", "jax", "device",
"load_avg"} plus the benchmark's own `extra` fields (host_memory, xla_flags, ...). `device` is
the first JAX device unless given (e.g. "none (TPU compile only)"); `with_jax=False` leaves jax
out (a benchmark that never imports it reports "jax": None, "device": None). `cpu_model()` and
`machine_busy_s()` (CPU seconds of all processes since boot, to tell a loaded host) serve the
benchmarks that time CPU work. Benchmarks import it as `common` (their folder is sys.path[0]).
"""

from __future__ import annotations

import os
import platform
from typing import Any

import numpy as np


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), else platform.processor()."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def machine_busy_s() -> float:
    """CPU seconds spent busy by all processes since boot (/proc/stat: all but idle, iowait)."""
    with open("/proc/stat") as f:
        fields = [int(v) for v in f.readline().split()[1:]]
    return (sum(fields[:8]) - fields[3] - fields[4]) / os.sysconf("SC_CLK_TCK")


def machine(*, with_jax: bool = True, device: str | None = None, **extra: Any) -> dict:
    """The machine description of the module docstring, `extra` fields last."""
    jax_version, first_device = None, device
    if with_jax:
        import jax

        jax_version = jax.__version__
        if first_device is None:
            first_device = str(jax.devices()[0])
    out = {
        "platform": platform.platform(),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "jax": jax_version,
        "device": first_device,
        "load_avg": [round(v, 2) for v in os.getloadavg()],
    }
    out.update(extra)
    return out
