"""Out-major kernels for inference on XLA:CPU: One2Any variables rearranged once so that every
matmul contracts its kernel's minor (contiguous) axis.

Flax keeps a Conv2d kernel as (kh, kw, Cin, O) and a Linear kernel as (in, out), so each conv
and dense layer multiplies activations (M, K) by a (K, O) matrix. XLA:CPU hands these dots to
YNNPACK, which at few rows (the UNet's small levels at batch 1) is up to 2x faster when the
kernel is stored (O, K) instead, as torch stores `weight` (benchmarks/README.md: measurements).
A transpose per call would stream the weights once more than it saves, so it is done once, here.
It is a CPU measure: `inference_variables` applies it only where the model runs its CPU-tuned
kernels (o2a_jax.nn.kernel_policy), and places the variables on the device either way.

`to_inference_layout(variables, config)` returns {"params": the params without any Conv2d /
Linear kernel, "batch_stats": unchanged, INFERENCE_KERNELS: {module path: {"kernel": ...}}}
with Conv2d kernels as (O, kh, kw, Cin) ("OHWI") and Linear kernels as (out, in); every other
variable (biases, norms, ConvTranspose2d kernels) is the same array. `Conv2d` and `Linear`
read a kernel from that collection where they find one (o2a_jax.nn.conv), so `model.apply`
takes the returned tree as it is, in any method. It is for inference only: gradients and
optimiser states refer to the "params" layout, which `from_inference_layout` restores exactly.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from o2a_jax.models.config import ModelConfig
from o2a_jax.models.structure import SEP, model_structure
from o2a_jax.nn.conv import INFERENCE_KERNELS, OUT_MAJOR_AXES, Conv2d, Linear
from o2a_jax.nn.kernel_policy import uses_cpu_kernels

# out-major -> Flax axes: the inverse permutations of OUT_MAJOR_AXES
_FROM_OUT_MAJOR = {n: tuple(int(a) for a in np.argsort(axes)) for n, axes in OUT_MAJOR_AXES.items()}


def _transposed(kernel: Any, axes: tuple[int, ...]) -> Any:
    """A numpy kernel as a numpy view (no copy: `jax.device_put` makes the one contiguous
    copy), a jax one transposed on its device."""
    if isinstance(kernel, np.ndarray):
        return kernel.transpose(axes)
    return jnp.transpose(kernel, axes)


def out_major_modules(config: ModelConfig) -> list[str]:
    """Module paths ("unet/input_blocks_1_0/in_layers_2", ...) of every Conv2d and Linear."""
    _, types = model_structure(config)
    return sorted(path for path, mtype in types.items() if mtype in (Conv2d, Linear))


def _node(tree: dict, parts: list[str], where: str) -> dict:
    for p in parts:
        if not isinstance(tree, dict) or p not in tree:
            raise ValueError(f"{where}: no module {SEP.join(parts)!r} (at {p!r})")
        tree = tree[p]
    return tree


def _copy_dicts(tree: Any) -> Any:
    """The nested dicts of `tree` copied, its leaves shared."""
    return {k: _copy_dicts(v) for k, v in tree.items()} if isinstance(tree, dict) else tree


def to_inference_layout(variables: dict[str, Any], config: ModelConfig) -> dict[str, Any]:
    """One2Any(config) variables ({"params", "batch_stats"}) -> the out-major inference tree
    (module docstring). numpy kernels become transposed views (so `jax.device_put` of the
    result holds each kernel once), jax kernels are transposed on their device; the input tree
    is not modified. Raises ValueError naming the module if a Conv2d / Linear kernel is
    missing or not of the shape One2Any(config) gives it (e.g. already out-major).
    """
    if INFERENCE_KERNELS in variables:
        raise ValueError(f"variables: already in the inference layout ({INFERENCE_KERNELS!r})")
    if "params" not in variables:
        raise ValueError(f"variables: expected a 'params' collection, got {sorted(variables)}")
    leaves, _ = model_structure(config)
    params = _copy_dicts(variables["params"])
    kernels: dict[str, Any] = {}
    for path in out_major_modules(config):
        parts = path.split(SEP)
        module = _node(params, parts, "variables['params']")
        if "kernel" not in module:
            raise ValueError(f"variables['params']: module {path!r} has no 'kernel'")
        kernel = module.pop("kernel")
        expected = tuple(leaves[SEP.join(["params", path, "kernel"])].shape)
        if tuple(jnp.shape(kernel)) != expected:
            raise ValueError(
                f"variables['params']: {path!r} kernel has shape {tuple(jnp.shape(kernel))}, "
                f"expected {expected} (the Flax layout of this config)"
            )
        target = kernels
        for p in parts:
            target = target.setdefault(p, {})
        target["kernel"] = _transposed(kernel, OUT_MAJOR_AXES[jnp.ndim(kernel)])
    return {**variables, "params": params, INFERENCE_KERNELS: kernels}


def from_inference_layout(variables: dict[str, Any]) -> dict[str, Any]:
    """The inverse of `to_inference_layout`: kernels back into "params" in the Flax layout
    (exact: transposes only)."""
    if INFERENCE_KERNELS not in variables:
        raise ValueError(f"variables: no {INFERENCE_KERNELS!r} collection to convert back")
    params = _copy_dicts(variables["params"])

    def restore(tree: dict, parts: list[str]) -> None:
        for name, sub in tree.items():
            if name == "kernel" and not isinstance(sub, dict):
                node = params
                for p in parts:
                    node = node.setdefault(p, {})
                node["kernel"] = _transposed(sub, _FROM_OUT_MAJOR[jnp.ndim(sub)])
            else:
                restore(sub, [*parts, name])

    restore(variables[INFERENCE_KERNELS], [])
    rest = {k: v for k, v in variables.items() if k != INFERENCE_KERNELS}
    return {**rest, "params": params}


def inference_variables(
    variables: dict[str, Any], config: ModelConfig, device: jax.Device | None = None
) -> dict[str, Any]:
    """`variables` placed on `device` (default `jax.devices()[0]`) for inference: in the
    out-major layout where `config.conv_impl` runs the CPU-tuned kernels on that device's
    platform, unchanged elsewhere (and when already out-major)."""
    device = jax.devices()[0] if device is None else device
    cpu_kernels = uses_cpu_kernels(config.conv_impl, device.platform)
    if cpu_kernels and INFERENCE_KERNELS not in variables:
        variables = to_inference_layout(variables, config)
    return jax.device_put(variables, device)
