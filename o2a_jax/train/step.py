"""The train step: per-device gradients under `jax.shard_map`, then the optax update.

`make_train_step` builds the jitted, donated `train_step(state, batch, rng) -> (state, metrics)`
for plain data parallelism, FSDP and ZeRO-2 (o2a_jax.train.sharding). It never branches on the
data and has static shapes: it compiles once per run whatever the number of symmetries, valid
pixels or skipped updates in a batch.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from jax.sharding import PartitionSpec as P

from o2a_jax.models.inputs import model_inputs, query_options
from o2a_jax.run_config import DEFAULT_FROZEN_GROUPS, TrainConfig
from o2a_jax.train import sharding
from o2a_jax.train.losses import roc_loss_terms
from o2a_jax.train.state import TrainState, state_shardings


def _split_frozen(params: dict, frozen: tuple[str, ...]) -> tuple[dict, dict]:
    trainable = {k: v for k, v in params.items() if k not in frozen}
    fixed = {k: v for k, v in params.items() if k in frozen}
    return trainable, fixed


def _micro_batches(batch: dict, k: int) -> dict:
    """(B, ...) -> (k, B / k, ...) for the accumulation scan."""
    return jax.tree.map(lambda x: x.reshape((k, x.shape[0] // k) + x.shape[1:]), batch)


def normalized_loss(
    loss_sum: jax.Array,
    count: jax.Array,
    global_count: jax.Array,
    normalization: str,
    groups: int = 1,
) -> jax.Array:
    """A batch loss from one device's `roc_loss_terms` (sum, count), inside shard_map.

    "global": the sum over every device over `global_count` (every device's count, psum-ed);
    "official": each device's own mean averaged over devices, over `groups` (the micro-batches
    whose losses the step adds up). Replicated float32 scalar; 0 where no pixel is masked.
    """
    axes = sharding.batch_axes()
    if normalization == "official":
        return jax.lax.pmean(loss_sum / jnp.maximum(count, 1.0), axes) / groups
    return jax.lax.psum(loss_sum, axes) / jnp.maximum(global_count, 1.0)


def device_gradients(
    state: TrainState,
    batch: dict,
    rng: jax.Array,
    *,
    model: nn.Module,
    loss_beta: float,
    accumulation_steps: int,
    frozen: tuple[str, ...] = DEFAULT_FROZEN_GROUPS,
    param_specs: Any = None,
    gradient_specs: Any = None,
    loss_normalization: str = "global",
) -> tuple[jax.Array, Any, Any, dict]:
    """Global loss and its gradient from one device's rows (run under `sharding.data_parallel`).

    `loss_normalization` "global": the loss is the sum over every masked pixel of the global
    batch divided by their count; "official": each device's (and micro-batch's) mean over its
    own pixels, averaged over devices and micro-batches, as DDP's per-GPU losses give.

    The loss is the global `psum(sum) / psum(count)` over every device (`sharding.batch_axes`)
    and micro-batch and is differentiated as such: under shard_map the gradient of the replicated
    parameters then is the single-device full-batch gradient (no pmean of gradients). Frozen
    groups get a stop-gradient (their backward pass is never computed) and a zero gradient.
    Micro-batches (accumulation) run sequentially in a scan, each with its own BatchNorm batch
    statistics.

    With `param_specs` (FSDP: the parameters' `sharding.param_specs`, leaves split over `fsdp`)
    `state.params` holds this device's blocks, all-gathered once before the forward pass. With
    `gradient_specs` (FSDP and / or ZeRO-2: a spec per parameter leaf) the trainable
    parameters are cast to device-varying before differentiation, so each device gets its own
    contribution, and `sharding.reduce_gradient` sums them over all devices keeping only this
    device's block: the gradients come out as the local blocks of arrays with those specs
    (their global value is the same full-batch gradient), and no device keeps a whole summed
    gradient. Frozen groups' zero gradients come in `param_specs`' layout.

    Args:
      state: TrainState, parameters as `param_specs` (default replicated), the rest replicated;
        its opt_state is never read (the step passes None, so a sharded optimizer state is
        not gathered into shard_map).
      batch: this device's rows of a pair batch (o2a_jax.data.record fields).
      rng: replicated base key; the step uses `fold_in(fold_in(rng, step), device index)`.
    Returns:
      (loss, grads, new batch_stats averaged over devices, aux) with aux = {"valid_pixels",
      "sym_selected"}; all replicated except the gradients with `gradient_specs` and the
      frozen groups' zero gradients with `param_specs`.
    """
    axes = sharding.batch_axes()
    rng = sharding.device_rng(jax.random.fold_in(rng, state.step))
    count = jax.lax.psum(3.0 * jnp.sum(batch["query_mask"].astype(jnp.float32)), axes)
    params = state.params
    if param_specs is not None:
        params = sharding.gather_params(params, param_specs)
    trainable, fixed = _split_frozen(params, frozen)
    fixed = jax.lax.stop_gradient(fixed)
    if gradient_specs is not None:
        layout = jax.tree.map(lambda _: P(), params) if param_specs is None else param_specs
        trainable = sharding.device_varying(trainable, _split_frozen(layout, frozen)[0])

    def loss_fn(train_params, batch_stats, micro, key):
        variables = {"params": {**train_params, **fixed}, "batch_stats": batch_stats}
        out, updates = model.apply(
            variables,
            *model_inputs(micro),
            **query_options(micro),
            train=True,
            mutable=["batch_stats"],
            rngs={"dropout": key},
        )
        loss_sum, local, choice = roc_loss_terms(out["pred_nocs"], micro, beta=loss_beta)
        new_stats = jax.lax.pmean(updates.get("batch_stats", {}), axes)
        selected = jax.lax.psum(jnp.sum((choice > 0).astype(jnp.float32)), axes)
        loss = normalized_loss(loss_sum, local, count, loss_normalization, accumulation_steps)
        return loss, (new_stats, selected)

    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

    def micro_step(carry, inputs):
        grads_acc, loss_acc, stats, selected_acc = carry
        micro, index = inputs
        (loss, (stats, selected)), grads = grad_fn(
            trainable, stats, micro, jax.random.fold_in(rng, index)
        )
        grads_acc = jax.tree.map(jnp.add, grads_acc, grads)
        return (grads_acc, loss_acc + loss, stats, selected_acc + selected), None

    if accumulation_steps == 1:  # no loop: XLA sees (and fuses across) the whole step
        (loss, (batch_stats, selected)), grads = grad_fn(
            trainable, state.batch_stats, batch, jax.random.fold_in(rng, 0)
        )
    else:
        zeros = jax.tree.map(jnp.zeros_like, trainable)
        init = (zeros, jnp.zeros((), jnp.float32), state.batch_stats, jnp.zeros((), jnp.float32))
        micro = _micro_batches(batch, accumulation_steps)
        (grads, loss, batch_stats, selected), _ = jax.lax.scan(
            micro_step, init, (micro, jnp.arange(accumulation_steps))
        )
    if gradient_specs is not None:
        specs = _split_frozen(gradient_specs, frozen)[0]
        grads = jax.tree.map(sharding.reduce_gradient, grads, specs)
    frozen_blocks = _split_frozen(state.params, frozen)[1]
    grads = {**grads, **jax.tree.map(jnp.zeros_like, frozen_blocks)}
    num_samples = jax.lax.psum(jnp.float32(batch["query_mask"].shape[0]), axes)
    aux = {"valid_pixels": count / 3.0, "sym_selected": selected / num_samples}
    return loss, grads, batch_stats, aux


def apply_gradients(
    state: TrainState,
    loss: jax.Array,
    grads: Any,
    batch_stats: Any,
    aux: dict,
    *,
    optimizer: optax.GradientTransformation,
    mesh: jax.sharding.Mesh,
    shard_optimizer_state: bool,
) -> tuple[TrainState, dict]:
    """The optax update from `device_gradients` outputs (global view, GSPMD).

    Runs outside `shard_map`. The gradients come in the optimizer state's layout
    (`_gradient_specs`): with FSDP split over `fsdp` like the parameters, with
    `shard_optimizer_state` split over every device like the moments (sharding.zero_sharding),
    so XLA's partitioner runs the update on each device's block and all-gathers the new
    parameters to their own layout. A non-finite loss or gradient norm skips the whole update
    (params, batch_stats and opt_state unchanged, selected with `jnp.where`) and counts it. The
    new state has the layout of `state_shardings(state, mesh, shard_optimizer_state)`.

    Returns:
      (new state, metrics): replicated float32 scalars loss, grad_norm, param_norm,
      update_norm, valid_pixels, sym_selected (fraction of samples whose target is a symmetry
      candidate), skipped (0/1), consecutive_skips.
    """
    grad_norm = optax.tree.norm(grads)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    new_params = optax.apply_updates(state.params, updates)

    ok = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
    keep = functools.partial(jax.tree.map, lambda new, old: jnp.where(ok, new, old))
    new_state = TrainState(
        step=state.step + 1,
        params=keep(new_params, state.params),
        batch_stats=keep(batch_stats, state.batch_stats),
        opt_state=keep(opt_state, state.opt_state),
        skipped=state.skipped + (~ok).astype(jnp.int32),
        consecutive_skips=jnp.where(ok, 0, state.consecutive_skips + 1).astype(jnp.int32),
    )
    new_state = jax.lax.with_sharding_constraint(
        new_state, state_shardings(new_state, mesh, shard_optimizer_state)
    )
    metrics = {
        "loss": loss,
        "grad_norm": grad_norm,
        "param_norm": optax.tree.norm(new_state.params),
        "update_norm": jnp.where(ok, optax.tree.norm(updates), 0.0),
        "skipped": (~ok).astype(jnp.float32),
        "consecutive_skips": new_state.consecutive_skips.astype(jnp.float32),
        **aux,
    }
    return new_state, metrics


def _gradient_specs(
    params: dict, frozen: tuple[str, ...], mesh: jax.sharding.Mesh, zero: bool
) -> dict:
    """Specs of the gradients leaving shard_map: the optimizer state's layout, i.e. trainable
    leaves as `sharding.zero_spec` with `zero` (ZeRO-2), else as the parameters
    (`sharding.param_spec`); frozen leaves (no optimizer state) as the parameters."""

    def spec(x, trainable):
        if zero and trainable:
            return sharding.zero_spec(x.shape, mesh)
        return sharding.param_spec(x.shape, mesh)

    return {
        group: jax.tree.map(lambda x, t=group not in frozen: spec(x, t), tree)
        for group, tree in params.items()
    }


def make_train_step(
    *,
    model: nn.Module,
    optimizer: optax.GradientTransformation,
    train_cfg: TrainConfig,
    mesh: jax.sharding.Mesh,
    donate: bool = True,
) -> Callable[[TrainState, dict, jax.Array], tuple[TrainState, dict]]:
    """The jitted data-parallel / FSDP `train_step(state, batch, rng) -> (state, metrics)`.

    `batch` is a global batch split over every device (see sharding.host_to_global); `rng` is
    replicated and `state` laid out as `state_shardings(state, mesh,
    train_cfg.shard_optimizer_state)` (host_initial_state and checkpoint restores give that
    layout; the new state keeps it). Gradients per device under shard_map over both mesh axes
    (`device_gradients`, which never sees the optimizer state), then `apply_gradients`.
    FSDP (`fsdp` size > 1): each device all-gathers the parameters from its blocks at the
    start and the gradients are reduce-scattered back to the `fsdp` blocks. With
    `train_cfg.shard_optimizer_state` on more than one device this is ZeRO stage 2: gradients
    are reduce-scattered over every device to the optimizer state's layout, each device
    updates its block of the moments, and the parameter update is all-gathered (over `data`
    only under FSDP). An `fsdp` size of 1 is the plain data-parallel step: replicated
    parameters, no gathers. The state is donated.
    """
    zero = train_cfg.shard_optimizer_state and mesh.size > 1
    fsdp = mesh.shape[sharding.FSDP_AXIS] > 1
    frozen = train_cfg.frozen_groups

    def train_step(state: TrainState, batch: dict, rng: jax.Array):
        param_specs = sharding.param_specs(state.params, mesh)
        grad_specs = _gradient_specs(state.params, frozen, mesh, zero)
        per_device = functools.partial(
            device_gradients,
            model=model,
            loss_beta=train_cfg.loss_beta,
            accumulation_steps=train_cfg.accumulation_steps,
            frozen=frozen,
            param_specs=param_specs if fsdp else None,
            gradient_specs=grad_specs if zero or fsdp else None,
            loss_normalization=train_cfg.loss_normalization,
        )
        state_specs = TrainState(
            step=P(),
            params=param_specs,
            batch_stats=P(),
            opt_state=P(),
            skipped=P(),
            consecutive_skips=P(),
        )
        gradients = sharding.data_parallel(
            per_device, mesh, out_specs=(P(), grad_specs, P(), P()), state_specs=state_specs
        )
        loss, grads, batch_stats, aux = gradients(state.replace(opt_state=None), batch, rng)
        return apply_gradients(
            state,
            loss,
            grads,
            batch_stats,
            aux,
            optimizer=optimizer,
            mesh=mesh,
            shard_optimizer_state=train_cfg.shard_optimizer_state,
        )

    return jax.jit(train_step, donate_argnums=(0,) if donate else ())


def compile_step(step_fn, state_struct, batch_struct, rng_struct):
    """Lower on ShapeDtypeStructs and compile once; returns (compiled, seconds)."""
    start = time.perf_counter()
    compiled = step_fn.lower(state_struct, batch_struct, rng_struct).compile()
    return compiled, time.perf_counter() - start
