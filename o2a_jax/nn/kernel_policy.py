"""Which convolution algorithms a model runs, chosen by the backend it is compiled for.

A `ConvPolicy` is an immutable value carried by the model config (`ModelConfig.conv_impl`) and
passed to every `Conv2d`:
- "xla": every conv is `lax.conv_general_dilated` on the Flax (HWIO) kernel, the vendor
  convolution (TPU MXU, cuDNN). Right for every accelerator.
- "cpu_tuned": the algorithms measured fastest on XLA:CPU (Winograd F(2)/F(4), im2col, strided
  im2col in row blocks, 1 x 1 as one matmul; `o2a_jax.nn.conv.conv_algorithm` states the rule,
  `CpuConvRules` holds its thresholds). On a TPU or GPU these replace the vendor convolution
  with slices, pads and small dots, so they are never chosen there by default.
- "auto": "cpu_tuned" on the `cpu` backend, "xla" on every other one. The backend is the one
  the function is compiled for: builders that know their devices resolve the policy from them
  (`ModelConfig.for_devices`, `resolve_conv_impl(impl, platform_of(devices))`); a policy still
  "auto" at trace time is resolved from the abstract mesh of the trace (set inside
  `jax.shard_map` and under `jax.set_mesh`), else from `jax.default_backend()`.
The out-major inference kernel layout (`o2a_jax.inference.layout`) is a CPU measure of
the same kind: `uses_cpu_kernels` says where it applies.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Literal

import jax

ConvImpl = Literal["auto", "xla", "cpu_tuned"]
CONV_IMPLS = ("auto", "xla", "cpu_tuned")


@dataclass(frozen=True)
class CpuConvRules:
    """Thresholds of the "cpu_tuned" algorithm choice (`o2a_jax.nn.conv.conv_algorithm`).

    Rows are output pixels of the whole batch (B * H' * W'); byte sizes are float32 bytes.
    benchmarks/README.md has the XLA:CPU measurements behind each value.
    """

    winograd: bool = True  # False: no Winograd anywhere
    winograd_min_channels: int = 64  # min(Cin, O) of a Winograd conv
    winograd_f4_min_rows: int = 2304  # F(4x4) from this many rows (144 tiles) ...
    winograd_f4_min_side: int = 12  # ... and this min(H', W'); else F(2x2)
    im2col_max_rows: int = 256  # k x k convs with at most this many rows: one im2col matmul
    strided_im2col_min_channels: int = 64  # strided convs with this many inputs ...
    strided_im2col_min_batch: int = 2  # ... and images: im2col in blocks of output rows
    strided_chunk_bytes: int = 2 << 20  # patch bytes per block of the strided im2col


@dataclass(frozen=True)
class ConvPolicy:
    """How `Conv2d` computes: `impl` ("auto", "xla", "cpu_tuned") and the CPU thresholds."""

    impl: ConvImpl = "auto"
    cpu_rules: CpuConvRules = field(default_factory=CpuConvRules)

    def __post_init__(self) -> None:
        if self.impl not in CONV_IMPLS:
            raise ValueError(f"conv_impl: expected one of {CONV_IMPLS}, got {self.impl!r}")

    def resolved(self, platform: str | None = None) -> ConvPolicy:
        """This policy with "auto" replaced by the choice for `platform` (default: the
        platform of the current trace, `compile_platform()`)."""
        impl = resolve_conv_impl(self.impl, platform)
        return self if impl == self.impl else ConvPolicy(impl, self.cpu_rules)


def platform_of(devices: Iterable[Any]) -> str:
    """The one platform ("cpu", "tpu", "gpu", ...) of `devices` (jax devices, e.g. a mesh's
    `devices.flat` or a TPU topology's); ValueError for none or a mix."""
    platforms = {d.platform for d in devices}
    if len(platforms) != 1:
        raise ValueError(f"devices: expected one platform, got {sorted(platforms) or 'none'}")
    (platform,) = platforms
    return "gpu" if platform in ("cuda", "rocm") else platform


def compile_platform() -> str:
    """The platform the function being traced is compiled for: the abstract mesh's device
    platform where the trace has one (inside `jax.shard_map`, under `jax.set_mesh`), else
    `jax.default_backend()`."""
    device = getattr(jax.sharding.get_abstract_mesh(), "abstract_device", None)
    if device is not None:
        return platform_of([device])
    return jax.default_backend()


def resolve_conv_impl(impl: str, platform: str | None = None) -> str:
    """ "xla" or "cpu_tuned": `impl` itself unless it is "auto", which gives "cpu_tuned" on the
    "cpu" platform and "xla" on every other (default platform: `compile_platform()`)."""
    if impl not in CONV_IMPLS:
        raise ValueError(f"conv_impl: expected one of {CONV_IMPLS}, got {impl!r}")
    if impl != "auto":
        return impl
    platform = compile_platform() if platform is None else platform
    return "cpu_tuned" if platform == "cpu" else "xla"


def uses_cpu_kernels(impl: str, platform: str) -> bool:
    """Whether a model with `impl` runs the CPU-tuned algorithms on `platform`, and so whether
    the out-major inference kernel layout applies."""
    return resolve_conv_impl(impl, platform) == "cpu_tuned"
