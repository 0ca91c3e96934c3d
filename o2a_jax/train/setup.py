"""`setup(cfg, mesh)`: everything a train step needs, built once from the experiment config.

The training loop, the benchmarks (`benchmarks/train_step.py`, `benchmarks/tpu_compile.py`),
the train-step parity tool and the tests all build their step here, so they compile the
program `train.py` runs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import flax.linen as nn
import jax
import optax

from o2a_jax.experiment import ExperimentConfig
from o2a_jax.train.optim import make_optimizer, official_schedule
from o2a_jax.train.state import (
    TrainState,
    abstract_params,
    abstract_state,
    build_model,
    make_init_fn,
)
from o2a_jax.train.step import make_gradient_step, make_train_step


@dataclass(frozen=True)
class TrainSetup:
    """model: the One2Any (or a stand-in) with its conv policy resolved for the mesh's devices;
    optimizer / schedule: AdamW with the official groups and lr; init_fn: rng -> fresh
    TrainState; abstract: the state as ShapeDtypeStructs carrying `shardings`, what checkpoints
    restore into and the step is lowered on; step: the jitted, donated
    `train_step(state, batch, rng) -> (state, metrics)`; gradient_step: the same step un-jitted
    and also returning the gradients, `(state, batch, rng) -> (state, metrics, grads)`, for
    tools that compare them (o2a_jax.parity.train_step)."""

    model: nn.Module
    optimizer: optax.GradientTransformation
    schedule: optax.Schedule
    init_fn: Callable[[jax.Array], TrainState]
    abstract: TrainState
    shardings: TrainState
    step: Callable
    gradient_step: Callable


def setup(
    cfg: ExperimentConfig, mesh: jax.sharding.Mesh, model: nn.Module | None = None
) -> TrainSetup:
    """The TrainSetup of `cfg` on `mesh` (`model` replaces the configured One2Any: tests'
    stand-ins with the same call signature). Nothing is computed or compiled."""
    tc = cfg.train
    model = build_model(cfg, mesh.devices.flat) if model is None else model
    optimizer = make_optimizer(tc, abstract_params(model, cfg.data.crop_size))
    init_fn = make_init_fn(model, optimizer, cfg.data.crop_size)
    abstract, shardings = abstract_state(init_fn, mesh, tc.shard_optimizer_state)
    parts = {"model": model, "optimizer": optimizer, "train_cfg": tc, "mesh": mesh}
    return TrainSetup(
        model, optimizer, official_schedule(tc), init_fn, abstract, shardings,
        make_train_step(**parts), make_gradient_step(**parts),
    )  # fmt: skip
