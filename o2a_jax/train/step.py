"""The train step: per-device gradients under `jax.shard_map`, then the optax update.

`make_train_step` builds the jitted, donated `train_step(state, batch, rng) -> (state, metrics)`
for plain data parallelism, FSDP and ZeRO-2 (o2a_jax.train.sharding). It never branches on the
data and has static shapes: it compiles once per run whatever the number of symmetries, valid
pixels or skipped updates in a batch.
"""

from __future__ import annotations

import dataclasses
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
from o2a_jax.run_config import TrainConfig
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


@dataclasses.dataclass(frozen=True)
class GradientLayout:
    """How the parameters come into `device_gradients` and the gradients leave it.

    With `param_specs` (FSDP: the parameters' `sharding.param_specs`, leaves split over `fsdp`)
    `state.params` holds this device's blocks, all-gathered once before the forward pass. With
    `gradient_specs` (FSDP and / or ZeRO-2: a spec per parameter leaf) the trainable
    parameters are cast to device-varying before differentiation, so each device gets its own
    contribution, and `sharding.reduce_gradient` sums them over all devices keeping only this
    device's block: the gradients come out as the local blocks of arrays with those specs
    (their global value is the same full-batch gradient), and no device keeps a whole summed
    gradient. Frozen groups' zero gradients come in `param_specs`' layout. None: replicated.
    """

    param_specs: Any = None
    gradient_specs: Any = None

    def trainable_params(self, blocks: dict, frozen: tuple[str, ...]) -> tuple[dict, dict]:
        """(trainable, fixed) whole parameters from this device's `blocks`, the fixed ones
        (the `frozen` groups) under a stop-gradient."""
        params = blocks
        if self.param_specs is not None:
            params = sharding.gather_params(params, self.param_specs)
        trainable, fixed = _split_frozen(params, frozen)
        fixed = jax.lax.stop_gradient(fixed)
        if self.gradient_specs is not None:
            specs = self.param_specs
            layout = jax.tree.map(lambda _: P(), params) if specs is None else specs
            trainable = sharding.device_varying(trainable, _split_frozen(layout, frozen)[0])
        return trainable, fixed

    def full_gradients(self, grads: dict, blocks: dict, frozen: tuple[str, ...]) -> dict:
        """The trainable `grads` reduced to `gradient_specs`, plus zeros like the `frozen`
        groups' `blocks`."""
        if self.gradient_specs is not None:
            specs = _split_frozen(self.gradient_specs, frozen)[0]
            grads = jax.tree.map(sharding.reduce_gradient, grads, specs)
        frozen_blocks = _split_frozen(blocks, frozen)[1]
        return {**grads, **jax.tree.map(jnp.zeros_like, frozen_blocks)}


REPLICATED = GradientLayout()
"""Plain data parallelism: replicated parameters and gradients."""


def _roc_loss_fn(model: nn.Module, train_cfg: TrainConfig, fixed: dict, count: jax.Array):
    """`loss_fn(trainable, batch_stats, micro, key) -> (loss, (batch_stats, selected))`: one
    micro-batch's share of the normalized ROC loss (`count`: the global masked-pixel count),
    its BatchNorm statistics averaged over devices, and how many samples chose a symmetry
    candidate (summed over devices)."""
    axes = sharding.batch_axes()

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
        loss_sum, local, choice = roc_loss_terms(out["pred_nocs"], micro, beta=train_cfg.loss_beta)
        new_stats = jax.lax.pmean(updates.get("batch_stats", {}), axes)
        selected = jax.lax.psum(jnp.sum((choice > 0).astype(jnp.float32)), axes)
        loss = normalized_loss(
            loss_sum, local, count, train_cfg.loss_normalization, train_cfg.accumulation_steps
        )
        return loss, (new_stats, selected)

    return loss_fn


def _accumulated(grad_fn, trainable, batch_stats, batch: dict, rng: jax.Array, steps: int):
    """(loss, grads, batch_stats, selected) of `grad_fn` (value_and_grad of `_roc_loss_fn`)
    summed over `steps` micro-batches of `batch` run in sequence, micro-batch i with dropout
    key `fold_in(rng, i)` and the statistics the previous one left."""
    if steps == 1:  # no loop: XLA sees (and fuses across) the whole step
        (loss, (batch_stats, selected)), grads = grad_fn(
            trainable, batch_stats, batch, jax.random.fold_in(rng, 0)
        )
        return loss, grads, batch_stats, selected

    def micro_step(carry, inputs):
        grads_acc, loss_acc, stats, selected_acc = carry
        micro, index = inputs
        (loss, (stats, selected)), grads = grad_fn(
            trainable, stats, micro, jax.random.fold_in(rng, index)
        )
        grads_acc = jax.tree.map(jnp.add, grads_acc, grads)
        return (grads_acc, loss_acc + loss, stats, selected_acc + selected), None

    zeros = jax.tree.map(jnp.zeros_like, trainable)
    init = (zeros, jnp.zeros((), jnp.float32), batch_stats, jnp.zeros((), jnp.float32))
    micro = _micro_batches(batch, steps)
    (grads, loss, batch_stats, selected), _ = jax.lax.scan(
        micro_step, init, (micro, jnp.arange(steps))
    )
    return loss, grads, batch_stats, selected


def device_gradients(
    state: TrainState,
    batch: dict,
    rng: jax.Array,
    *,
    model: nn.Module,
    train_cfg: TrainConfig,
    layout: GradientLayout = REPLICATED,
) -> tuple[jax.Array, Any, Any, dict]:
    """Global loss and its gradient from one device's rows (run under `sharding.data_parallel`).

    The loss (`train_cfg.loss_beta`, `loss_normalization`: see `normalized_loss`) is the global
    one over every device (`sharding.batch_axes`) and micro-batch and is differentiated as
    such: under shard_map the gradient of the replicated parameters then is the single-device
    full-batch gradient (no pmean of gradients). `train_cfg.frozen_groups` get a stop-gradient
    (their backward pass is never computed) and a zero gradient. `accumulation_steps`
    micro-batches run sequentially in a scan, each with its own BatchNorm batch statistics.
    `layout` says how the parameters come in and the gradients leave (FSDP / ZeRO-2).

    Args:
      state: TrainState, parameters as `layout.param_specs` (default replicated), the rest
        replicated; its opt_state is never read (the step passes None, so a sharded optimizer
        state is not gathered into shard_map).
      batch: this device's rows of a pair batch (o2a_jax.data.record fields).
      rng: replicated base key; the step uses `fold_in(fold_in(rng, step), device index)`.
    Returns:
      (loss, grads, new batch_stats averaged over devices, aux) with aux = {"valid_pixels",
      "sym_selected"}; all replicated except the gradients with `layout.gradient_specs` and
      the frozen groups' zero gradients with `layout.param_specs`.
    """
    axes = sharding.batch_axes()
    rng = sharding.device_rng(jax.random.fold_in(rng, state.step))
    count = jax.lax.psum(3.0 * jnp.sum(batch["query_mask"].astype(jnp.float32)), axes)
    frozen = train_cfg.frozen_groups
    trainable, fixed = layout.trainable_params(state.params, frozen)
    grad_fn = jax.value_and_grad(_roc_loss_fn(model, train_cfg, fixed, count), has_aux=True)
    loss, grads, batch_stats, selected = _accumulated(
        grad_fn, trainable, state.batch_stats, batch, rng, train_cfg.accumulation_steps
    )
    grads = layout.full_gradients(grads, state.params, frozen)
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


def make_gradient_step(
    *,
    model: nn.Module,
    optimizer: optax.GradientTransformation,
    train_cfg: TrainConfig,
    mesh: jax.sharding.Mesh,
) -> Callable[[TrainState, dict, jax.Array], tuple[TrainState, dict, Any]]:
    """The un-jitted `(state, batch, rng) -> (state, metrics, grads)` that `make_train_step`
    jits; `grads` (the full-batch gradients in the optimizer state's layout) are for tools that
    compare them (o2a_jax.parity.train_step).

    `batch` is a global batch split over every device (see sharding.host_to_global); `rng` is
    replicated and `state` laid out as `state_shardings(state, mesh,
    train_cfg.shard_optimizer_state)` (train.state's first states and checkpoint restores give
    that layout; the new state keeps it). Gradients per device under shard_map over both mesh
    axes (`device_gradients`, which never sees the optimizer state), then `apply_gradients`.
    FSDP (`fsdp` size > 1): each device all-gathers the parameters from its blocks at the
    start and the gradients are reduce-scattered back to the `fsdp` blocks. With
    `train_cfg.shard_optimizer_state` on more than one device this is ZeRO stage 2: gradients
    are reduce-scattered over every device to the optimizer state's layout, each device
    updates its block of the moments, and the parameter update is all-gathered (over `data`
    only under FSDP). An `fsdp` size of 1 is the plain data-parallel step: replicated
    parameters, no gathers.
    """
    zero = train_cfg.shard_optimizer_state and mesh.size > 1
    fsdp = mesh.shape[sharding.FSDP_AXIS] > 1
    update = functools.partial(
        apply_gradients,
        optimizer=optimizer,
        mesh=mesh,
        shard_optimizer_state=train_cfg.shard_optimizer_state,
    )

    def gradient_step(state: TrainState, batch: dict, rng: jax.Array):
        param_specs = sharding.param_specs(state.params, mesh)
        grad_specs = _gradient_specs(state.params, train_cfg.frozen_groups, mesh, zero)
        layout = GradientLayout(
            param_specs=param_specs if fsdp else None,
            gradient_specs=grad_specs if zero or fsdp else None,
        )
        per_device = functools.partial(
            device_gradients, model=model, train_cfg=train_cfg, layout=layout
        )
        state_specs = TrainState(P(), param_specs, P(), P(), P(), P())  # all but params: P()
        gradients = sharding.data_parallel(
            per_device, mesh, out_specs=(P(), grad_specs, P(), P()), state_specs=state_specs
        )
        loss, grads, batch_stats, aux = gradients(state.replace(opt_state=None), batch, rng)
        new_state, metrics = update(state, loss, grads, batch_stats, aux)
        return new_state, metrics, grads

    return gradient_step


def make_train_step(
    *,
    model: nn.Module,
    optimizer: optax.GradientTransformation,
    train_cfg: TrainConfig,
    mesh: jax.sharding.Mesh,
    donate: bool = True,
) -> Callable[[TrainState, dict, jax.Array], tuple[TrainState, dict]]:
    """The jitted data-parallel / FSDP `train_step(state, batch, rng) -> (state, metrics)`:
    `make_gradient_step` (its arguments and layouts) without the gradients out. The state is
    donated."""
    gradient_step = make_gradient_step(
        model=model, optimizer=optimizer, train_cfg=train_cfg, mesh=mesh
    )

    def train_step(state: TrainState, batch: dict, rng: jax.Array):
        new_state, metrics, _ = gradient_step(state, batch, rng)
        return new_state, metrics

    return jax.jit(train_step, donate_argnums=(0,) if donate else ())


def compile_step(step_fn, state_struct, batch_struct, rng_struct):
    """Lower on ShapeDtypeStructs and compile once; returns (compiled, seconds)."""
    start = time.perf_counter()
    compiled = step_fn.lower(state_struct, batch_struct, rng_struct).compile()
    return compiled, time.perf_counter() - start
