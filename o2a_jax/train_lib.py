"""Training library: mesh -> input -> shapes -> shardings -> step -> checkpoint -> loop.

`train(cfg, workdir, ...)` runs one experiment end to end; `make_train_step` builds the pure,
data-parallel step used by it and by the tests. The step never branches on the data source and
has static shapes: it compiles once per run whatever the number of symmetries, valid pixels or
skipped updates in a batch.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.experimental import multihost_utils
from jax.sharding import PartitionSpec as P
from tensorboardX import SummaryWriter

from o2a_jax import parallel
from o2a_jax.checkpoint import Checkpointer, CheckpointError
from o2a_jax.config import to_dict
from o2a_jax.convert.init_from import load_init_weights
from o2a_jax.data.loader import PairLoader, loader_from_config, open_source
from o2a_jax.losses import roc_loss_terms
from o2a_jax.models.config import ModelConfig
from o2a_jax.models.one2any import One2Any
from o2a_jax.models.structure import host_init
from o2a_jax.optim import make_optimizer, official_schedule
from o2a_jax.train_config import ExperimentConfig, TrainConfig

log = logging.getLogger(__name__)

FROZEN = ("vae",)
"""Default top-level parameter groups that are never trained (no gradients, no optimizer
state); a run uses `TrainConfig.frozen_groups`."""


class TrainingDiverged(RuntimeError):
    """Too many consecutive non-finite updates: the run stops."""


@flax.struct.dataclass
class TrainState:
    """Training state. `step` counts batches consumed (skipped updates included).

    Everything is replicated over `data` except, with `train.shard_optimizer_state`, the
    optimizer state (ZeRO stage 2); parameters and their optimizer state split over `fsdp`
    (`state_shardings`).
    """

    step: jax.Array  # () int32
    params: Any
    batch_stats: Any
    opt_state: Any
    skipped: jax.Array  # () int32, total skipped (non-finite) updates
    consecutive_skips: jax.Array  # () int32


# ----------------------------------------------------------------------------------- input
def model_inputs(batch: dict[str, jax.Array]) -> tuple[jax.Array, jax.Array]:
    """(query_rgb (B,H,W,3) in [0,1], ref_cond (B,H,W,7) = [ref RGB, ref ROC, ref mask])."""
    ref_cond = jnp.concatenate(
        [batch["ref_rgb"], batch["ref_roc"], batch["ref_mask"].astype(jnp.float32)[..., None]],
        axis=-1,
    )
    return batch["query_rgb"], ref_cond


def make_loader(cfg: ExperimentConfig, source=None) -> PairLoader:
    """This process's loader of host-local batches (global_batch_size / process_count pairs).

    `source` (random-access pairs) defaults to the one `cfg.data` names.
    """
    return loader_from_config(
        cfg.data,
        open_source(cfg.data) if source is None else source,
        global_batch_size=cfg.train.global_batch_size,
        process_index=jax.process_index(),
        process_count=jax.process_count(),
    )


# ----------------------------------------------------------------------------------- shapes
def build_model(cfg: ExperimentConfig, devices=None) -> nn.Module:
    """One2Any from the model config (BatchNorm statistics per device or over `data`), its
    conv algorithms resolved for the platform of `devices` (default: `jax.devices()`; pass the
    mesh's devices, e.g. a TPU topology's when compiling for one from a CPU host)."""
    model_cfg = cfg.model.for_devices(jax.devices() if devices is None else devices)
    if cfg.train.bn_stats == "global":
        model_cfg = dataclasses.replace(model_cfg, bn_axis_name=parallel.DATA_AXIS)
    return One2Any(model_cfg)


def dummy_inputs(batch: int, size: int) -> tuple[jax.Array, jax.Array]:
    """Zero (query_rgb, ref_cond) of the model's input shapes, for init and eval_shape."""
    return jnp.zeros((batch, size, size, 3)), jnp.zeros((batch, size, size, 7))


def make_init_fn(
    model: nn.Module, optimizer: optax.GradientTransformation, image_size: int
) -> Callable[[jax.Array], TrainState]:
    """`init(rng) -> TrainState` (fresh parameters, zero counters)."""

    def init(rng):
        variables = model.init(rng, *dummy_inputs(1, image_size), train=False)
        params = variables["params"]
        return TrainState(
            step=jnp.zeros((), jnp.int32),
            params=params,
            batch_stats=variables.get("batch_stats", {}),
            opt_state=optimizer.init(params),
            skipped=jnp.zeros((), jnp.int32),
            consecutive_skips=jnp.zeros((), jnp.int32),
        )

    return init


def state_shardings(state: TrainState, mesh: jax.sharding.Mesh, shard_optimizer_state: bool):
    """TrainState of NamedShardings for `state` (arrays or ShapeDtypeStructs) on `mesh`.

    Parameters split over `fsdp` (parallel.param_sharding; replicated when its size is 1) and
    their optimizer state likewise, or with `shard_optimizer_state` over every device
    (parallel.zero_sharding: per device 1 / N of the AdamW moments, e.g. 7.06 GB -> 0.88 GB for
    sd15 on 8 devices); step counters and BatchNorm statistics replicated.
    """
    replicated = parallel.replicated(mesh)
    shardings = jax.tree.map(lambda _: replicated, state)
    opt_sharding = parallel.zero_sharding if shard_optimizer_state else parallel.param_sharding
    return shardings.replace(
        params=parallel.param_sharding(state.params, mesh),
        opt_state=opt_sharding(state.opt_state, mesh),
    )


def host_initial_state(
    model_config: ModelConfig,
    seed: int,
    optimizer: optax.GradientTransformation,
    mesh: jax.sharding.Mesh,
    shard_optimizer_state: bool,
) -> TrainState:
    """Fresh One2Any TrainState from `host_init` draws (numpy `seed`), laid out on `mesh`.

    Same distributions as the modules' initialisers (o2a_jax.models.structure) but drawn with
    numpy on the host, so no XLA compilation of the model's init: on a 2-core CPU that compile
    alone took about a minute for `tiny`. Every process draws the same values from the same
    seed; each puts only its addressable shards. Shardings: `state_shardings`.
    """
    variables = host_init(model_config, seed=seed)
    zero = np.zeros((), np.int32)
    host = TrainState(
        step=zero,
        params=variables["params"],
        batch_stats=variables.get("batch_stats", {}),
        opt_state=jax.eval_shape(optimizer.init, variables["params"]),
        skipped=zero,
        consecutive_skips=zero,
    )
    shardings = state_shardings(host, mesh, shard_optimizer_state)
    params = parallel.host_put(host.params, shardings.params)
    return TrainState(  # three distinct counters: the step donates every buffer
        step=parallel.host_put(zero, shardings.step),
        params=params,
        batch_stats=parallel.host_put(host.batch_stats, shardings.batch_stats),
        opt_state=jax.jit(optimizer.init, out_shardings=shardings.opt_state)(params),
        skipped=parallel.host_put(zero, shardings.skipped),
        consecutive_skips=parallel.host_put(zero, shardings.consecutive_skips),
    )


def abstract_state(
    init_fn: Callable[[jax.Array], TrainState],
    mesh: jax.sharding.Mesh,
    shard_optimizer_state: bool,
) -> tuple[TrainState, TrainState]:
    """(TrainState of ShapeDtypeStructs carrying their shardings, TrainState of those
    NamedShardings) of `init_fn`'s state on `mesh` (`state_shardings`); nothing is computed.
    What a checkpoint restores into and what a step is lowered on."""
    shapes = jax.eval_shape(init_fn, jax.random.PRNGKey(0))
    shardings = state_shardings(shapes, mesh, shard_optimizer_state)
    return _struct_like(shapes, shardings), shardings


def _check_like(state: TrainState, abstract: TrainState) -> None:
    """Raise if `state` differs from the traced init's tree, shapes or dtypes (a bug here)."""
    got = jax.tree.map(lambda x: (x.shape, x.dtype), state)
    want = jax.tree.map(lambda x: (tuple(x.shape), x.dtype), abstract)
    if jax.tree.structure(got) != jax.tree.structure(want) or got != want:
        raise AssertionError("host-drawn TrainState differs from the traced init's structure")


def abstract_params(model: nn.Module, image_size: int) -> Any:
    """Parameter ShapeDtypeStructs of `model` (no computation)."""
    shapes = jax.eval_shape(
        lambda r: model.init(r, *dummy_inputs(1, image_size), train=False),
        jax.random.PRNGKey(0),
    )
    return shapes["params"]


# ----------------------------------------------------------------------------------- step
def _split_frozen(params: dict, frozen: tuple[str, ...]) -> tuple[dict, dict]:
    trainable = {k: v for k, v in params.items() if k not in frozen}
    fixed = {k: v for k, v in params.items() if k in frozen}
    return trainable, fixed


def _micro_batches(batch: dict, k: int) -> dict:
    """(B, ...) -> (k, B / k, ...) for the accumulation scan."""
    return jax.tree.map(lambda x: x.reshape((k, x.shape[0] // k) + x.shape[1:]), batch)


def device_gradients(
    state: TrainState,
    batch: dict,
    rng: jax.Array,
    *,
    model: nn.Module,
    loss_beta: float,
    accumulation_steps: int,
    frozen: tuple[str, ...] = FROZEN,
    param_specs: Any = None,
    gradient_specs: Any = None,
    loss_normalization: str = "global",
) -> tuple[jax.Array, Any, Any, dict]:
    """Global loss and its gradient from one device's rows (run under `parallel.data_parallel`).

    `loss_normalization` "global": the loss is the sum over every masked pixel of the global
    batch divided by their count; "official": each device's (and micro-batch's) mean over its
    own pixels, averaged over devices and micro-batches, as DDP's per-GPU losses give.

    The loss is the global `psum(sum) / psum(count)` over every device (`parallel.batch_axes`)
    and micro-batch and is differentiated as such: under shard_map the gradient of the replicated
    parameters then is the single-device full-batch gradient (no pmean of gradients). Frozen
    groups get a stop-gradient (their backward pass is never computed) and a zero gradient.
    Micro-batches (accumulation) run sequentially in a scan, each with its own BatchNorm batch
    statistics.

    With `param_specs` (FSDP: the parameters' `parallel.param_specs`, leaves split over `fsdp`)
    `state.params` holds this device's blocks, all-gathered once before the forward pass. With
    `gradient_specs` (FSDP and / or ZeRO-2: a spec per parameter leaf) the trainable
    parameters are cast to device-varying before differentiation, so each device gets its own
    contribution, and `parallel.reduce_gradient` sums them over all devices keeping only this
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
    axes = parallel.batch_axes()
    rng = parallel.device_rng(jax.random.fold_in(rng, state.step))
    count = jax.lax.psum(3.0 * jnp.sum(batch["query_mask"].astype(jnp.float32)), axes)
    denom = jnp.maximum(count, 1.0)
    params = state.params
    if param_specs is not None:
        params = parallel.gather_params(params, param_specs)
    trainable, fixed = _split_frozen(params, frozen)
    fixed = jax.lax.stop_gradient(fixed)
    if gradient_specs is not None:
        layout = jax.tree.map(lambda _: P(), params) if param_specs is None else param_specs
        trainable = parallel.device_varying(trainable, _split_frozen(layout, frozen)[0])

    def loss_fn(train_params, batch_stats, micro, key):
        variables = {"params": {**train_params, **fixed}, "batch_stats": batch_stats}
        out, updates = model.apply(
            variables,
            *model_inputs(micro),
            train=True,
            mutable=["batch_stats"],
            rngs={"dropout": key},
        )
        loss_sum, _, choice = roc_loss_terms(out["pred_nocs"], micro, beta=loss_beta)
        new_stats = jax.lax.pmean(updates.get("batch_stats", {}), axes)
        selected = jax.lax.psum(jnp.sum((choice > 0).astype(jnp.float32)), axes)
        if loss_normalization == "official":
            local = 3.0 * jnp.sum(micro["query_mask"].astype(jnp.float32))
            own_mean = loss_sum / jnp.maximum(local, 1.0)
            return jax.lax.pmean(own_mean, axes) / accumulation_steps, (new_stats, selected)
        return jax.lax.psum(loss_sum, axes) / denom, (new_stats, selected)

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
        grads = jax.tree.map(parallel.reduce_gradient, grads, specs)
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
    `shard_optimizer_state` split over every device like the moments (parallel.zero_sharding),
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
    leaves as `parallel.zero_spec` with `zero` (ZeRO-2), else as the parameters
    (`parallel.param_spec`); frozen leaves (no optimizer state) as the parameters."""

    def spec(x, trainable):
        if zero and trainable:
            return parallel.zero_spec(x.shape, mesh)
        return parallel.param_spec(x.shape, mesh)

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

    `batch` is a global batch split over every device (see parallel.host_to_global); `rng` is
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
    fsdp = mesh.shape[parallel.FSDP_AXIS] > 1
    frozen = train_cfg.frozen_groups

    def train_step(state: TrainState, batch: dict, rng: jax.Array):
        param_specs = parallel.param_specs(state.params, mesh)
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
        gradients = parallel.data_parallel(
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


# ----------------------------------------------------------------------------------- compile
def setup_compilation_cache(directory: str | Path) -> None:
    """Enable JAX's persistent compilation cache in `directory` (every compile is cached)."""
    jax.config.update("jax_compilation_cache_dir", str(Path(directory).absolute()))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def compile_step(step_fn, state_struct, batch_struct, rng_struct):
    """Lower on ShapeDtypeStructs and compile once; returns (compiled, seconds)."""
    start = time.perf_counter()
    compiled = step_fn.lower(state_struct, batch_struct, rng_struct).compile()
    return compiled, time.perf_counter() - start


def _struct(tree: Any, sharding) -> Any:
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), tree)


def _struct_like(tree: Any, shardings: Any) -> Any:
    """ShapeDtypeStructs of `tree` with the matching leaf of the `shardings` tree."""
    return jax.tree.map(
        lambda x, sh: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sh), tree, shardings
    )


# ----------------------------------------------------------------------------------- writers
class MetricWriter:
    """JSON lines (`metrics.jsonl`) and TensorBoard events (`tb/`), written by process 0 only."""

    def __init__(self, workdir: Path):
        self._active = jax.process_index() == 0
        if self._active:
            self._jsonl = open(workdir / "metrics.jsonl", "a", encoding="utf-8")  # noqa: SIM115
            self._tb = SummaryWriter(str(workdir / "tb"))

    def write(self, step: int, metrics: dict[str, float]) -> None:
        if not self._active:
            return
        self._jsonl.write(json.dumps({"step": step, **metrics}) + "\n")
        self._jsonl.flush()
        for name, value in metrics.items():
            self._tb.add_scalar(f"train/{name}", value, step)
        self._tb.flush()

    def close(self) -> None:
        if self._active:
            self._jsonl.close()
            self._tb.close()


class _Preemption:
    """SIGTERM flag; with several processes, a process stops when any process got the signal."""

    def __init__(self):
        self.requested = False
        self._previous = signal.signal(signal.SIGTERM, self._handle)

    def _handle(self, signum, frame):
        del signum, frame
        self.requested = True

    def any_requested(self) -> bool:
        return _agree(self.requested)

    def restore(self) -> None:
        signal.signal(signal.SIGTERM, self._previous)


# ----------------------------------------------------------------------------------- state
def initial_state(
    *,
    cfg: ExperimentConfig,
    model: nn.Module,
    optimizer: optax.GradientTransformation,
    mesh: jax.sharding.Mesh,
    checkpointer: Checkpointer,
    resume: bool,
    resume_from: str | None,
    init_from: str | None,
) -> tuple[TrainState, jax.Array, dict | None, str]:
    """(state, base rng, data state or None, origin) by the precedence rule.

    Own latest checkpoint in the workdir > `resume_from` checkpoint directory > `init_from`
    converted weights > fresh initialisation. `resume=True` without any checkpoint raises.
    Nothing here catches a restore error. The state comes laid out as `state_shardings` on
    `mesh` whatever mesh a restored checkpoint was saved from.
    """
    image_size = cfg.data.crop_size
    replicated = parallel.replicated(mesh)
    init_fn = make_init_fn(model, optimizer, image_size)
    base_rng = jax.random.PRNGKey(cfg.train.seed)
    abstract, shardings = abstract_state(init_fn, mesh, cfg.train.shard_optimizer_state)
    abstract_tree = {"train": abstract, "rng": _struct(base_rng, replicated)}

    def restored(ckpt: Checkpointer, origin: str):
        # orbax raises on any structure / shape / dtype difference from the abstract state
        tree, data_state, _ = ckpt.restore(abstract_tree)
        return tree["train"], tree["rng"], data_state, origin

    if checkpointer.latest_step() is not None:
        return restored(checkpointer, f"resumed {checkpointer.directory}")
    if resume_from:
        folder = Path(resume_from)
        if not folder.is_dir():
            raise CheckpointError(f"--resume: {resume_from} is not a directory")
        if (folder / "checkpoints").is_dir():  # a run's workdir
            folder = folder / "checkpoints"
        other = Checkpointer(folder, max_to_keep=cfg.train.max_to_keep, async_save=False)
        try:
            return restored(other, f"resumed from {resume_from}")
        finally:
            other.close()
    if resume:
        raise CheckpointError(
            f"--resume: no checkpoint under {checkpointer.directory} and no --resume PATH given"
        )
    if isinstance(model, One2Any):
        state = host_initial_state(
            model.config, cfg.train.seed, optimizer, mesh, cfg.train.shard_optimizer_state
        )
        _check_like(state, abstract)
    else:  # another module (tests' stand-ins): its own jitted init
        state = jax.jit(init_fn, out_shardings=shardings)(base_rng)
    if init_from:  # the loaded weights come replicated: back to the state's layout
        state = jax.device_put(_load_pretrained(state, cfg, init_from, mesh), shardings)
        return state, jax.device_put(base_rng, replicated), None, f"init from {init_from}"
    return state, jax.device_put(base_rng, replicated), None, "fresh initialisation"


def _load_pretrained(state: TrainState, cfg: ExperimentConfig, path: str, mesh) -> TrainState:
    """A fresh state with params / batch_stats from `path` (o2a_jax.convert.init_from kinds).

    The optimizer state stays the fresh one (zero moments): --init-from starts a new run.
    """
    fresh = jax.device_get({"params": state.params, "batch_stats": state.batch_stats})
    variables, what = load_init_weights(path, cfg.model, fresh)
    log.info("init from %s", what)
    sharding = parallel.replicated(mesh)
    return state.replace(
        params=parallel.host_to_replicated(variables["params"], sharding),
        batch_stats=parallel.host_to_replicated(variables.get("batch_stats", {}), sharding),
    )


# ----------------------------------------------------------------------------------- loop
def _host_metrics(metrics: dict) -> dict[str, float]:
    return {k: float(v) for k, v in jax.device_get(metrics).items()}


def train(
    cfg: ExperimentConfig,
    workdir: str | Path,
    *,
    resume: bool = False,
    resume_from: str | None = None,
    init_from: str | None = None,
    profile_steps: int | None = None,
    source=None,
    model: nn.Module | None = None,
) -> dict[str, Any]:
    """Train `cfg` in `workdir`; returns a summary dict (final step, last metrics, timings).

    Writes `config.json` (resolved config), `checkpoints/`, `metrics.jsonl`, `tb/` and, with
    profiling, `profile/`. `source` replaces the configured pair source and `model` the
    configured One2Any (same call signature; tests and benchmarks).
    Raises TrainingDiverged after `max_consecutive_skips` consecutive non-finite updates.
    """
    workdir = Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    setup_compilation_cache(cfg.train.compile_cache_dir or workdir / "jax_cache")

    # mesh
    mesh = parallel.make_mesh(shape=cfg.parallel.resolve(jax.device_count()))
    cfg.train.check_devices(mesh.size)
    log.info("mesh: %s over %d processes", dict(mesh.shape), jax.process_count())

    # input (an epoch-based length resolves from the source's size)
    source = open_source(cfg.data) if source is None else source
    if cfg.train.epochs:
        cfg = dataclasses.replace(cfg, train=cfg.train.for_dataset(len(source)))
        log.info(
            "length: %d epochs of %d pairs at batch %d = %d steps, decay over %d steps",
            cfg.train.epochs,
            len(source),
            cfg.train.global_batch_size,
            cfg.train.steps,
            cfg.train.decay_steps,
        )
    tc = cfg.train
    loader = make_loader(cfg, source)
    config_dict = to_dict(cfg)
    if jax.process_index() == 0:
        (workdir / "config.json").write_text(json.dumps(config_dict, indent=2) + "\n")

    # shapes
    model = build_model(cfg, mesh.devices.flat) if model is None else model
    optimizer = make_optimizer(tc, abstract_params(model, cfg.data.crop_size))
    schedule = official_schedule(tc)

    # shardings + checkpoint
    checkpointer = Checkpointer(
        workdir / "checkpoints", max_to_keep=tc.max_to_keep, async_save=tc.async_checkpoint
    )
    state, rng, data_state, origin = initial_state(
        cfg=cfg,
        model=model,
        optimizer=optimizer,
        mesh=mesh,
        checkpointer=checkpointer,
        resume=resume,
        resume_from=resume_from,
        init_from=init_from,
    )
    if data_state is not None:
        loader.restore(data_state)
    start_step = int(state.step)
    log.info("state: %s at step %d", origin, start_step)

    # step
    step_fn = make_train_step(model=model, optimizer=optimizer, train_cfg=tc, mesh=mesh)
    iterator: Iterator = iter(loader)
    summary: dict[str, Any] = {"origin": origin, "start_step": start_step}
    writer = MetricWriter(workdir)
    preemption = _Preemption()
    profile_steps = tc.profile_steps if profile_steps is None else profile_steps
    profiling_until: int | None = None  # step at which to stop tracing; -1 once stopped
    try:
        compiled = None
        window_start, window_steps, data_wait, last = time.perf_counter(), 0, 0.0, {}
        loop_start = window_start
        for step in range(start_step, tc.steps):
            t_data = time.perf_counter()
            batch = parallel.host_to_global(next(iterator), mesh)
            data_wait += time.perf_counter() - t_data
            if compiled is None:
                batch_struct = _struct(batch, parallel.batch_sharding(mesh))
                compiled, seconds = compile_step(
                    step_fn,
                    _struct_like(state, jax.tree.map(lambda x: x.sharding, state)),
                    batch_struct,
                    _struct(rng, parallel.replicated(mesh)),
                )
                summary["compile_seconds"] = seconds
                log.info("train step compiled in %.1f s", seconds)
                window_start = loop_start = time.perf_counter()  # budgets exclude the compile
            state, metrics = compiled(state, batch, rng)
            window_steps += 1
            host = _host_metrics(metrics)
            done = step + 1
            if profile_steps and profiling_until is None and step == start_step:
                jax.profiler.start_trace(str(workdir / "profile"))
                profiling_until = done + profile_steps
            elif profiling_until is not None and done == profiling_until:
                jax.profiler.stop_trace()
                profiling_until = -1
            if host["consecutive_skips"] >= tc.max_consecutive_skips:
                raise TrainingDiverged(
                    f"step {done}: {int(host['consecutive_skips'])} consecutive updates had a "
                    f"non-finite loss or gradient (last loss {host['loss']}, grad_norm "
                    f"{host['grad_norm']}); stopping (train.max_consecutive_skips="
                    f"{tc.max_consecutive_skips})"
                )
            if done % tc.log_every == 0 or done == tc.steps:
                elapsed = time.perf_counter() - window_start
                rate = window_steps / max(elapsed, 1e-9)
                updates = done - int(state.skipped)
                host.update(
                    lr=float(schedule(max(updates - 1, 0))),  # of the last update
                    steps_per_sec=rate,
                    pairs_per_sec=rate * tc.global_batch_size,
                    data_wait_frac=data_wait / max(elapsed, 1e-9),
                    skipped_total=float(state.skipped),
                )
                writer.write(done, host)
                eta = (tc.steps - done) / max(rate, 1e-9)
                log.info(
                    "step %d/%d loss %.5f pairs/s %.1f ETA %s",
                    done,
                    tc.steps,
                    host["loss"],
                    host["pairs_per_sec"],
                    _hms(eta),
                )
                window_start, window_steps, data_wait = time.perf_counter(), 0, 0.0
            last = host
            stop = preemption.any_requested()
            out_of_time = bool(tc.max_train_seconds) and _agree(
                time.perf_counter() - loop_start > tc.max_train_seconds
            )
            if done % tc.checkpoint_every == 0 or done == tc.steps or stop or out_of_time:
                checkpointer.save(done, {"train": state, "rng": rng}, loader.state(), config_dict)
            if stop or out_of_time:
                reason = "SIGTERM" if stop else f"time budget {tc.max_train_seconds:g} s spent"
                log.warning("%s: saved step %d, stopping", reason, done)
                summary["stopped_early"] = reason
                break
        summary.update(final_step=int(state.step), last_metrics=last)
    finally:
        if profiling_until is not None and profiling_until >= 0:
            jax.profiler.stop_trace()
        preemption.restore()
        checkpointer.close()
        writer.close()
        close = getattr(loader, "close", None)
        if callable(close):
            close()
    summary["state"] = state
    return summary


def _agree(flag: bool) -> bool:
    """True if `flag` is True on any process (every process calls; process-local otherwise)."""
    if jax.process_count() == 1:
        return flag
    return bool(np.any(multihost_utils.process_allgather(np.asarray([flag], np.int32))))


def _hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    s = int(round(seconds))
    return f"{s // 3600:d}:{s % 3600 // 60:02d}:{s % 60:02d}"
