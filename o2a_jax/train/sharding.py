"""Data parallelism and FSDP on the 2-D `data` x `fsdp` mesh; host-local -> global batches; the
per-device wrapper.

Layout (`make_mesh`, sizes from the config's `parallel.mesh`; `fsdp = 1` is pure data parallelism):
- the batch splits along its leading axis over every device, `P(('data', 'fsdp'))`; device
  (d, f) holds rows of linear index d F + f, so each device's rows and BatchNorm batch
  statistics are those of the same device of a 1-D mesh of D F devices. Batch splits, loss
  reductions and ZeRO splits name only the axes of size > 1 (`batch_axes`), so `fsdp = 1`
  compiles exactly the data-parallel program of a 1-D `data` mesh;
- parameters split their largest axis divisible by F over `fsdp` (`param_spec`) and are
  replicated over `data`; BatchNorm statistics and step counters are replicated;
- the optimizer state follows the parameters, or with ZeRO stage 2 splits over every device
  (`zero_spec`; each device keeps 1 / (D F) of every AdamW moment and of the gradient).
`data_parallel(fn, mesh)` runs `fn(state, batch, rng)` per device under `jax.shard_map` (pmap
semantics over both axes) inside the caller's `jax.jit`. The per-device function all-gathers
the parameters it holds a block of (`gather_params`); gradients leave it in the optimizer
state's layout (`reduce_gradient`).

Gradient rule (a measured trap): under shard_map's default
`check_vma`, the gradient of a replicated (axis-invariant) parameter comes out already summed over
the axes the batch is split over. So the per-device function must form the *global* loss first,
`psum(loss_sum) / psum(count)` over `batch_axes()`, and differentiate that; its gradient then equals
the single-device full-batch gradient. A `pmean` of the gradients on top would make them N times
too large and must not be added. Sharded gradients take the explicit route instead: the
parameters are cast to device-varying (`device_varying`), so each device differentiates only its
own rows, and `reduce_gradient` sums the contributions (a psum over the axes the gradient is not
split over, then a reduce-scatter over those it is split over).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from o2a_jax.run_config import DATA_AXIS, FSDP_AXIS, MESH_AXES


def make_mesh(devices: list | None = None, shape: Mapping[str, int] | None = None) -> Mesh:
    """The 2-D mesh (`data`, `fsdp`) over `devices` (default: all devices of all processes).

    `shape` maps both axes to their sizes, e.g. {"data": 4, "fsdp": 2}, product = the device
    count (`ParallelConfig.resolve` gives it from the config); default
    {"data": len(devices), "fsdp": 1}. Devices fill the mesh in their order, `fsdp` minor, so
    an fsdp group is consecutive devices (of one process where the group fits in it).
    """
    devices = jax.devices() if devices is None else list(devices)
    shape = {DATA_AXIS: len(devices), FSDP_AXIS: 1} if shape is None else dict(shape)
    if set(shape) != set(MESH_AXES) or math.prod(shape.values()) != len(devices):
        raise ValueError(
            f"mesh shape {shape}: expected the sizes of {MESH_AXES} with product "
            f"{len(devices)} (the device count)"
        )
    grid = np.asarray(devices).reshape([shape[axis] for axis in MESH_AXES])
    return Mesh(grid, MESH_AXES)


def batch_axes(mesh: Mesh | None = None) -> tuple[str, ...]:
    """The mesh axes the batch splits over and losses, statistics and ZeRO state span.

    Those of size > 1 in mesh order (`('data',)` when every size is 1): all devices, while a
    size-1 `fsdp` axis is left out of every spec and collective. `mesh=None` inside
    `data_parallel` (sizes of the traced mesh).
    """
    size = jax.lax.axis_size if mesh is None else (lambda axis: mesh.shape[axis])
    return tuple(axis for axis in MESH_AXES if size(axis) > 1) or (DATA_AXIS,)


def _entry(axes: tuple[str, ...]) -> str | tuple[str, ...]:
    """One PartitionSpec entry for `axes`: the name alone when there is one."""
    return axes[0] if len(axes) == 1 else axes


def replicated(mesh: Mesh) -> NamedSharding:
    """Sharding of a full copy on every device (step counters, BatchNorm statistics, rng)."""
    return NamedSharding(mesh, P())


def sharded_spec(
    shape: tuple[int, ...], num_devices: int, axis: str | tuple[str, ...] = DATA_AXIS
) -> P:
    """Spec splitting the largest axis of `shape` divisible by `num_devices` over mesh `axis`.

    `axis` is a mesh axis name or a tuple of names (their devices in mesh order). The first
    such array axis wins a tie; `P()` (replicated) when no axis divides evenly, e.g. the scalar
    step counts of Adam or a (4,) bias on 8 devices, or when `num_devices` is 1.
    """
    best = None
    for dim, size in enumerate(shape):
        if size >= num_devices and size % num_devices == 0:
            if best is None or size > shape[best]:
                best = dim
    if best is None or num_devices == 1:
        return P()
    return P(*([None] * best), axis)


def param_spec(shape: tuple[int, ...], mesh: Mesh) -> P:
    """FSDP rule for a parameter (and, without ZeRO, its optimizer state): `sharded_spec` over
    `fsdp`, replicated over `data`; `P()` when the fsdp size is 1."""
    return sharded_spec(shape, mesh.shape[FSDP_AXIS], FSDP_AXIS)


def zero_spec(shape: tuple[int, ...], mesh: Mesh) -> P:
    """ZeRO rule for optimizer state and gradients: `sharded_spec` over every device
    (`batch_axes`), else, where no axis divides by the device count, `param_spec`."""
    spec = sharded_spec(shape, mesh.size, _entry(batch_axes(mesh)))
    return param_spec(shape, mesh) if spec == P() else spec


def param_specs(tree: Any, mesh: Mesh) -> Any:
    """`param_spec` of every leaf of `tree` (arrays or ShapeDtypeStructs), e.g. shard_map specs."""
    return jax.tree.map(lambda x: param_spec(x.shape, mesh), tree)


def param_sharding(tree: Any, mesh: Mesh) -> Any:
    """Per-leaf NamedShardings of `param_specs`: the storage layout of the parameters."""
    return jax.tree.map(lambda x: NamedSharding(mesh, param_spec(x.shape, mesh)), tree)


def zero_sharding(tree: Any, mesh: Mesh) -> Any:
    """Per-leaf NamedShardings of `zero_spec`, for the optimizer state (ZeRO stage 2).

    `tree` holds arrays or ShapeDtypeStructs. Each device stores and updates 1 / N of the AdamW
    moments from its block of the reduce-scattered gradient (`reduce_gradient`); the new
    parameters are all-gathered to their `param_sharding`.
    """
    return jax.tree.map(lambda x: NamedSharding(mesh, zero_spec(x.shape, mesh)), tree)


def host_put(tree: Any, shardings: Any) -> Any:
    """Host numpy leaves -> global arrays with the matching leaf of the `shardings` tree.

    Each process fills its own devices from its copy. Every process must pass the same values
    (e.g. drawn from the same seed or read from the same file); nothing is communicated.
    """

    def place(value: Any, sharding: NamedSharding) -> jax.Array:
        value = np.asarray(value)
        return jax.make_array_from_callback(value.shape, sharding, lambda index: value[index])

    return jax.tree.map(place, tree, shardings)


def host_to_replicated(tree: Any, sharding: NamedSharding) -> Any:
    """`host_put` with one `sharding` for every leaf (e.g. `replicated(mesh)`)."""
    return host_put(tree, jax.tree.map(lambda _: sharding, tree))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Sharding of batch arrays: split along the leading (batch) axis over every device."""
    return NamedSharding(mesh, P(_entry(batch_axes(mesh))))


def host_to_global(batch: dict[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
    """Assemble each process's host-local batch into global arrays split over every device.

    Args:
      batch: this process's rows, every leaf (B_local, ...), B_local = global batch /
        process count (process i holds rows [i B_local, (i + 1) B_local)).
      mesh: the `make_mesh` mesh.
    Returns:
      The same dict of global jax arrays (B_local x process count, ...), `batch_sharding`.
    """
    sharding = batch_sharding(mesh)
    n_local = len(mesh.local_devices)
    out = {}
    for name, value in batch.items():
        value = np.asarray(value)
        if value.ndim == 0 or value.shape[0] % n_local:
            raise ValueError(
                f"batch['{name}']: leading dim {value.shape[:1]} is not divisible by the "
                f"{n_local} local devices"
            )
        out[name] = jax.make_array_from_process_local_data(sharding, value)
    return out


def data_parallel(
    fn: Callable[..., Any], mesh: Mesh, out_specs: Any = None, state_specs: Any = None
) -> Callable[..., Any]:
    """Run `fn(state, batch, rng) -> outputs` per device over both mesh axes.

    `batch` is split (`batch_sharding`), `rng` replicated, and `state` laid out by
    `state_specs` (a spec tree prefix of it; default `P()`, replicated), e.g. the parameters'
    `param_specs`. By default every output leaf must be axis-invariant (replicated): `fn`
    reduces its metrics and running statistics with `psum` / `pmean` over `batch_axes()`;
    `out_specs` (a spec tree prefix of the outputs) declares split outputs instead, such as
    reduce-scattered gradients. Use inside `jax.jit`.
    """
    out_specs = P() if out_specs is None else out_specs
    state_specs = P() if state_specs is None else state_specs
    in_specs = (state_specs, batch_sharding(mesh).spec, P())
    return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs)


def _spec_axes(spec: P) -> tuple[str, ...]:
    """The mesh axes a spec splits over, in spec order."""
    names: list[str] = []
    for entry in spec:
        if entry is not None:
            names.extend(entry if isinstance(entry, tuple) else (entry,))
    return tuple(names)


def gather_params(blocks: Any, specs: Any) -> Any:
    """Whole parameters from this device's blocks (`param_specs` layout), inside `data_parallel`.

    A tiled all-gather over `fsdp` of every split leaf; its transpose is a reduce-scatter, so
    a gradient taken through it lands back in the blocks' layout. Replicated leaves pass.
    """

    def gather(block: jax.Array, spec: P) -> jax.Array:
        if spec == P():
            return block
        return jax.lax.all_gather(block, FSDP_AXIS, axis=len(spec) - 1, tiled=True)

    return jax.tree.map(gather, blocks, specs)


def device_varying(tree: Any, specs: Any) -> Any:
    """Cast every leaf of `tree` to varying over every `batch_axes()`, inside `data_parallel`.

    `specs` gives each leaf's layout (the axes it already varies over: those it is split over,
    or all-gathered from). A gradient taken with respect to the result is this device's own
    contribution only (no implicit sum), to be summed by `reduce_gradient`.
    """

    def cast(x: jax.Array, spec: P) -> jax.Array:
        axes = tuple(a for a in batch_axes() if a not in _spec_axes(spec))
        return jax.lax.pcast(x, axes, to="varying")

    return jax.tree.map(cast, tree, specs)


def reduce_gradient(grad: jax.Array, spec: P) -> jax.Array:
    """Sum one device's whole gradient contribution over every device, keeping its `spec` block.

    Inside `data_parallel`. `spec` is the gradient's layout (`param_spec` or `zero_spec` of the
    parameter's shape): a psum over the `batch_axes()` it does not split over, then a tiled
    reduce-scatter over those it does (the result is this device's block of a global array
    with that spec). `P()`: a psum over all, replicated.
    """
    split = _spec_axes(spec)
    summed = tuple(a for a in batch_axes() if a not in split)
    if summed:
        grad = jax.lax.psum(grad, summed)
    if not split:
        return grad
    return jax.lax.psum_scatter(grad, _entry(split), scatter_dimension=len(spec) - 1, tiled=True)


def device_rng(rng: jax.Array) -> jax.Array:
    """Per-device key inside `data_parallel`: `fold_in(rng, linear device index)`, the index
    over `batch_axes()` (d F + f; the `data` index when `fsdp` is 1)."""
    return jax.random.fold_in(rng, jax.lax.axis_index(_entry(batch_axes())))


def structs(tree: Any, sharding: jax.sharding.Sharding) -> Any:
    """ShapeDtypeStructs of `tree`'s leaves, each with `sharding`."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), tree)


def structs_like(tree: Any, shardings: Any) -> Any:
    """ShapeDtypeStructs of `tree`'s leaves with the matching leaf of the `shardings` tree."""
    return jax.tree.map(
        lambda x, sh: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sh), tree, shardings
    )
