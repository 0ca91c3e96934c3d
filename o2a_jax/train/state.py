"""The training state: its type, its layout on the mesh, and where a run's first state comes from.

`TrainState` holds parameters, BatchNorm statistics, the optimizer state and the step / skip
counters. `state_shardings` lays it out on the `data` x `fsdp` mesh (o2a_jax.train.sharding);
`initial_state` picks, in order, the run's own latest checkpoint, `--resume PATH`, `--init-from`
weights or a fresh host-drawn initialisation, always in that layout.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from o2a_jax.checkpoint import (
    RNG,
    TRAIN,
    Checkpointer,
    CheckpointError,
    checkpoints_dir,
    run_tree,
)
from o2a_jax.convert.init_from import load_init_weights
from o2a_jax.experiment import ExperimentConfig
from o2a_jax.models.config import ModelConfig
from o2a_jax.models.inputs import dummy_inputs
from o2a_jax.models.one2any import One2Any
from o2a_jax.models.structure import abstract_variables, host_init
from o2a_jax.train import sharding

log = logging.getLogger(__name__)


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


def build_model(cfg: ExperimentConfig, devices=None) -> nn.Module:
    """One2Any from the model config (BatchNorm statistics per device or over `data`), its
    conv algorithms resolved for the platform of `devices` (default: `jax.devices()`; pass the
    mesh's devices, e.g. a TPU topology's when compiling for one from a CPU host)."""
    model_cfg = cfg.model.for_devices(jax.devices() if devices is None else devices)
    if cfg.train.bn_stats == "global":
        model_cfg = dataclasses.replace(model_cfg, bn_axis_name=sharding.DATA_AXIS)
    return One2Any(model_cfg)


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

    Parameters split over `fsdp` (sharding.param_sharding; replicated when its size is 1) and
    their optimizer state likewise, or with `shard_optimizer_state` over every device
    (sharding.zero_sharding: per device 1 / N of the AdamW moments, e.g. 7.06 GB -> 0.88 GB for
    sd15 on 8 devices); step counters and BatchNorm statistics replicated.
    """
    replicated = sharding.replicated(mesh)
    shardings = jax.tree.map(lambda _: replicated, state)
    opt_sharding = sharding.zero_sharding if shard_optimizer_state else sharding.param_sharding
    return shardings.replace(
        params=sharding.param_sharding(state.params, mesh),
        opt_state=opt_sharding(state.opt_state, mesh),
    )


def place_state(
    variables: dict, optimizer: optax.GradientTransformation, shardings: TrainState
) -> TrainState:
    """A step-0 TrainState of host `variables` ({"params", "batch_stats"}, numpy or arrays)
    laid out as `shardings`, with a fresh optimizer state (zero moments) made on the devices.

    Each process puts only its addressable shards, so every process must pass the same values.
    """
    zero = np.zeros((), np.int32)
    params = sharding.host_put(variables["params"], shardings.params)
    return TrainState(  # three distinct counters: the step donates every buffer
        step=sharding.host_put(zero, shardings.step),
        params=params,
        batch_stats=sharding.host_put(variables.get("batch_stats", {}), shardings.batch_stats),
        opt_state=jax.jit(optimizer.init, out_shardings=shardings.opt_state)(params),
        skipped=sharding.host_put(zero, shardings.skipped),
        consecutive_skips=sharding.host_put(zero, shardings.consecutive_skips),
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
    seed; each puts only its addressable shards. Shardings: `state_shardings` (`initial_state`
    takes them from its TrainSetup instead).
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
    return place_state(variables, optimizer, state_shardings(host, mesh, shard_optimizer_state))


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
    return sharding.structs_like(shapes, shardings), shardings


def _check_like(state: TrainState, abstract: TrainState) -> None:
    """Raise if `state` differs from the traced init's tree, shapes or dtypes (a bug here)."""
    got = jax.tree.map(lambda x: (x.shape, x.dtype), state)
    want = jax.tree.map(lambda x: (tuple(x.shape), x.dtype), abstract)
    if jax.tree.structure(got) != jax.tree.structure(want) or got != want:
        raise AssertionError("host-drawn TrainState differs from the traced init's structure")


def abstract_params(model: nn.Module, image_size: int) -> Any:
    """Parameter ShapeDtypeStructs of `model` (no computation)."""
    return abstract_variables(model, image_size)["params"]


class BuiltTraining(Protocol):
    """What `initial_state` reads of a train.setup.TrainSetup (a Protocol, not an import:
    setup builds on this module)."""

    model: nn.Module
    optimizer: optax.GradientTransformation
    init_fn: Callable[[jax.Array], TrainState]
    abstract: TrainState  # ShapeDtypeStructs carrying `shardings`
    shardings: TrainState  # NamedShardings, `state_shardings` on the run's mesh


def initial_state(
    *,
    cfg: ExperimentConfig,
    built: BuiltTraining,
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
    `mesh` whatever mesh a restored checkpoint was saved from. `built` is `setup(cfg, mesh)`:
    its abstract state and shardings are reused, so the model's init is traced once per run.
    """
    replicated = sharding.replicated(mesh)
    base_rng = jax.random.PRNGKey(cfg.train.seed)
    abstract_tree = run_tree(built.abstract, sharding.structs(base_rng, replicated))

    def restored(ckpt: Checkpointer, origin: str):
        # orbax raises on any structure / shape / dtype difference from the abstract state
        tree, data_state, _ = ckpt.restore(abstract_tree)
        return tree[TRAIN], tree[RNG], data_state, origin

    if checkpointer.latest_step() is not None:
        return restored(checkpointer, f"resumed {checkpointer.directory}")
    if resume_from:
        folder = Path(resume_from)
        if not folder.is_dir():
            raise CheckpointError(f"--resume: {resume_from} is not a directory")
        folder = checkpoints_dir(folder) or folder  # a run's workdir or a checkpoint folder
        other = Checkpointer(folder, max_to_keep=cfg.train.max_to_keep, async_save=False)
        try:
            return restored(other, f"resumed from {resume_from}")
        finally:
            other.close()
    if resume:
        raise CheckpointError(
            f"--resume: no checkpoint under {checkpointer.directory} and no --resume PATH given"
        )
    if isinstance(built.model, One2Any):
        variables = host_init(built.model.config, seed=cfg.train.seed)
        state = place_state(variables, built.optimizer, built.shardings)
        _check_like(state, built.abstract)
    else:  # another module (tests' stand-ins): its own jitted init
        state = jax.jit(built.init_fn, out_shardings=built.shardings)(base_rng)
    if init_from:  # the loaded weights come replicated: back to the state's layout
        state = jax.device_put(_load_pretrained(state, cfg, init_from, mesh), built.shardings)
        return state, jax.device_put(base_rng, replicated), None, f"init from {init_from}"
    return state, jax.device_put(base_rng, replicated), None, "fresh initialisation"


def _load_pretrained(state: TrainState, cfg: ExperimentConfig, path: str, mesh) -> TrainState:
    """A fresh state with params / batch_stats from `path` (o2a_jax.convert.init_from kinds).

    The optimizer state stays the fresh one (zero moments): --init-from starts a new run.
    """
    fresh = jax.device_get({"params": state.params, "batch_stats": state.batch_stats})
    variables, what = load_init_weights(path, cfg.model, fresh)
    log.info("init from %s", what)
    replicated = sharding.replicated(mesh)
    return state.replace(
        params=sharding.host_to_replicated(variables["params"], replicated),
        batch_stats=sharding.host_to_replicated(variables.get("batch_stats", {}), replicated),
    )
