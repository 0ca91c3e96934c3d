"""Data parallelism: the `data` mesh, host-local -> global batches, and the per-device wrapper.

One mesh axis, `data`, spans every device of every process. Parameters and BatchNorm statistics
are replicated, the batch is split along its leading axis, and the optimizer state is either
replicated or sharded over `data` (`zero_sharding`, ZeRO stage 2: each device keeps 1 / N of
every AdamW moment and of the reduce-scattered gradient). `data_parallel(fn, mesh)` runs
`fn(state, batch, rng)` per device under `jax.shard_map` (pmap semantics) inside the caller's
`jax.jit`.

Gradient rule (measured trap, see /work/shared/reference/README.md): under shard_map's default
`check_vma`, the gradient of a replicated (axis-invariant) parameter comes out already summed over
`data`. So the per-device function must form the *global* loss first,
`psum(loss_sum) / psum(count)`, and differentiate that; its gradient then equals the
single-device full-batch gradient. A `pmean` of the gradients on top would make them N times too
large and must not be added.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

DATA_AXIS = "data"


def make_mesh(devices: list | None = None) -> Mesh:
    """A 1-D mesh with axis `data` over `devices` (default: all devices of all processes)."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    """Sharding of the training state: a full copy on every device."""
    return NamedSharding(mesh, P())


def sharded_spec(shape: tuple[int, ...], num_devices: int) -> P:
    """Spec splitting the largest axis of `shape` divisible by `num_devices` over `data`.

    The first such axis wins a tie; `P()` (replicated) when no axis divides evenly, e.g. the
    scalar step counts of Adam or a (4,) bias on 8 devices.
    """
    best = None
    for axis, size in enumerate(shape):
        if size >= num_devices and size % num_devices == 0:
            if best is None or size > shape[best]:
                best = axis
    if best is None or num_devices == 1:
        return P()
    return P(*([None] * best), DATA_AXIS)


def zero_sharding(tree: Any, mesh: Mesh) -> Any:
    """Per-leaf NamedShardings that split every leaf of `tree` over `data` (`sharded_spec`).

    `tree` holds arrays or ShapeDtypeStructs. Used for the optimizer state and gradients (ZeRO
    stage 2): each device stores and updates 1 / N of the AdamW moments from its slice of the
    reduce-scattered gradient (`reduce_scatter_gradient`); the new parameters are all-gathered.
    """
    return jax.tree.map(lambda x: NamedSharding(mesh, sharded_spec(x.shape, mesh.size)), tree)


def host_to_replicated(tree: Any, sharding: NamedSharding) -> Any:
    """Host numpy leaves -> global arrays with `sharding` (each process fills its own devices).

    Every process must pass the same values (e.g. drawn from the same seed or read from the
    same file); nothing is communicated.
    """

    def place(value: Any) -> jax.Array:
        value = np.asarray(value)
        return jax.make_array_from_callback(value.shape, sharding, lambda index: value[index])

    return jax.tree.map(place, tree)


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Sharding of batch arrays: split along the leading (batch) axis over `data`."""
    return NamedSharding(mesh, P(DATA_AXIS))


def host_to_global(batch: dict[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
    """Assemble each process's host-local batch into global arrays split over `data`.

    Args:
      batch: this process's rows, every leaf (B_local, ...), B_local = global batch /
        process count (process i holds rows [i B_local, (i + 1) B_local)).
      mesh: the `data` mesh.
    Returns:
      The same dict of global jax arrays (B_local x process count, ...).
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


def global_batch_struct(
    batch: dict[str, np.ndarray], mesh: Mesh, process_count: int
) -> dict[str, jax.ShapeDtypeStruct]:
    """ShapeDtypeStructs (with shardings) of the global batch built from a host-local batch."""
    sharding = batch_sharding(mesh)
    return {
        k: jax.ShapeDtypeStruct(
            (v.shape[0] * process_count,) + v.shape[1:], v.dtype, sharding=sharding
        )
        for k, v in batch.items()
    }


def data_parallel(fn: Callable[..., Any], mesh: Mesh, out_specs: Any = None) -> Callable[..., Any]:
    """Run `fn(state, batch, rng) -> outputs` per device over `data`.

    `state` and `rng` are replicated (`P()`), `batch` is split (`P('data')`). By default every
    output leaf must be axis-invariant (replicated): `fn` reduces its metrics and running
    statistics with `psum` / `pmean` over `DATA_AXIS`; `out_specs` (a spec tree prefix of the
    outputs) declares outputs split over `data` instead, such as reduce-scattered gradients.
    Use inside `jax.jit`.
    """
    out_specs = P() if out_specs is None else out_specs
    return jax.shard_map(fn, mesh=mesh, in_specs=(P(), P(DATA_AXIS), P()), out_specs=out_specs)


def reduce_scatter_gradient(grad: jax.Array) -> jax.Array:
    """Sum one device's gradient contribution over `data`, keeping this device's slice.

    Inside `data_parallel`. The slice is the one `sharded_spec` assigns (so the result is the
    local block of a global array with `zero_sharding`); leaves with no evenly divisible axis
    are summed whole (`psum`) and stay replicated.
    """
    spec = sharded_spec(grad.shape, jax.lax.axis_size(DATA_AXIS))
    if spec == P():
        return jax.lax.psum(grad, DATA_AXIS)
    return jax.lax.psum_scatter(grad, DATA_AXIS, scatter_dimension=len(spec) - 1, tiled=True)


def device_rng(rng: jax.Array) -> jax.Array:
    """Per-device key inside `data_parallel`: `fold_in(rng, axis_index('data'))`."""
    return jax.random.fold_in(rng, jax.lax.axis_index(DATA_AXIS))
