"""Data parallelism: the `data` mesh, host-local -> global batches, and the per-device wrapper.

One mesh axis, `data`, spans every device of every process. The training state is replicated,
the batch is split along its leading axis. `data_parallel(fn, mesh)` runs `fn(state, batch, rng)`
per device under `jax.shard_map` (pmap semantics) inside the caller's `jax.jit`.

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


def data_parallel(fn: Callable[..., tuple[Any, Any]], mesh: Mesh) -> Callable[..., tuple[Any, Any]]:
    """Run `fn(state, batch, rng) -> (state, metrics)` per device over `data`.

    `state` and `rng` are replicated (`P()`), `batch` is split (`P('data')`), and both outputs
    must be axis-invariant (replicated): `fn` reduces its metrics and running statistics with
    `psum` / `pmean` over `DATA_AXIS`. Use inside `jax.jit`.
    """
    return jax.shard_map(
        fn,
        mesh=mesh,
        in_specs=(P(), P(DATA_AXIS), P()),
        out_specs=(P(), P()),
    )


def device_rng(rng: jax.Array) -> jax.Array:
    """Per-device key inside `data_parallel`: `fold_in(rng, axis_index('data'))`."""
    return jax.random.fold_in(rng, jax.lax.axis_index(DATA_AXIS))
