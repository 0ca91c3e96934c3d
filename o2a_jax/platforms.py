"""Choose JAX's platforms before its backends start, so that a host without a TPU stays quiet.

With libtpu installed (the `dev` and `tpu` extras), JAX's default platform search starts the TPU
runtime even where no TPU is attached, and libtpu prints half a dozen probe errors (accelerator
type, worker hostnames, `libtpu_init_utils.cc`) that the user cannot act on. Where the user has
not chosen (`JAX_PLATFORMS` unset) and the PCI bus shows no Google TPU, the commands name the
platforms present instead: "cuda,cpu" with an NVIDIA device and the CUDA plugin, "rocm,cpu"
likewise, else "cpu". A TPU host, or a user's own choice, is left alone.
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import MutableMapping
from pathlib import Path

GOOGLE_PCI_VENDOR = "0x1ae0"
"""PCI vendor id of Google devices (the TPU chips of Cloud TPU VMs)."""

_GPU_PLATFORMS = (
    # (platform, device node that shows the hardware, plugin modules that provide it)
    ("cuda", "dev/nvidia0", ("jax_cuda13_plugin", "jax_cuda12_plugin")),
    ("rocm", "dev/kfd", ("jax_rocm7_plugin", "jax_rocm60_plugin", "jax_rocm6_plugin")),
)


def tpu_attached(root: Path = Path("/")) -> bool:
    """Whether a Google PCI device (a TPU chip) or a TPU device node is on this host."""
    for vendor in (root / "sys/bus/pci/devices").glob("*/vendor"):
        try:
            if vendor.read_text().strip().lower() == GOOGLE_PCI_VENDOR:
                return True
        except OSError:
            continue
    return any((root / "dev").glob("accel[0-9]*"))


def _plugin_installed(modules: tuple[str, ...]) -> bool:
    return any(importlib.util.find_spec(m) is not None for m in modules)


def platforms_without_tpu(root: Path = Path("/")) -> str:
    """The JAX_PLATFORMS value for a host without TPU: its GPU platform (device node present and
    plugin installed) before "cpu", or "cpu" alone."""
    for name, node, modules in _GPU_PLATFORMS:
        if (root / node).exists() and _plugin_installed(modules):
            return f"{name},cpu"
    return "cpu"


def choose_quiet_platforms(
    environ: MutableMapping[str, str] | None = None, root: Path = Path("/")
) -> str | None:
    """Set JAX_PLATFORMS in `environ` (default os.environ, so child processes inherit it) and in
    JAX's config where the user left it unset and no TPU is attached. Returns the value set, or
    None when nothing was changed. Call before anything starts a JAX backend."""
    environ = os.environ if environ is None else environ
    if environ.get("JAX_PLATFORMS") or tpu_attached(root):
        return None
    value = platforms_without_tpu(root)
    environ["JAX_PLATFORMS"] = value
    if environ is os.environ:
        import jax

        jax.config.update("jax_platforms", value)
    return value
