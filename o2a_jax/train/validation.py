"""The validation loss: the training loss on held-out pairs, with no gradient and no state change.

`data.validation` names the pairs (`DataConfig.validation_data`: in order, unshuffled,
unaugmented, the run's record settings); the loop computes the loss after the steps of
`TrainConfig.validation_steps` and logs it as `val_loss`. As the official `train.py`
`validate()`: the model in evaluation mode (BatchNorm running statistics, no dropout), the
symmetry-aware smooth-L1 loss of the training step, each global batch's loss normalised as
`train.loss_normalization` (a device's batch is one group: no micro-batches, no gradient memory
to save), and the mean over the whole global batches (the official running average over equal
batches; the last `pairs mod global_batch_size` pairs are left out). The official code logs
rank 0's share of its test split; this loss is over every device's.
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import flax.linen as nn
import jax
import numpy as np
from jax.sharding import PartitionSpec as P

from o2a_jax.config import ConfigError
from o2a_jax.data.config import DataConfig
from o2a_jax.data.loader import PairSource, loader_from_config
from o2a_jax.data.source_factory import open_source
from o2a_jax.experiment import ExperimentConfig
from o2a_jax.models.inputs import model_inputs, query_options
from o2a_jax.run_config import TrainConfig
from o2a_jax.train import host_reads, sharding
from o2a_jax.train.losses import roc_loss_terms
from o2a_jax.train.step import normalized_loss

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ValidationPairs:
    """The opened validation source: its config (`DataConfig.validation_data`) and pairs."""

    data: DataConfig
    source: PairSource


def open_pairs(cfg: ExperimentConfig) -> ValidationPairs | None:
    """The pairs of `cfg.data.validation`, opened now (before any step), or None without any.

    Raises ConfigError when they fill no global batch or `train.validation_every` is set
    without them; a source that cannot be opened raises its reader's error, noted with the key.
    """
    tc = cfg.train
    if not cfg.data.validation:
        if tc.validation_every:
            raise ConfigError(
                f"config key 'train.validation_every': {tc.validation_every}, but "
                "data.validation names no pairs"
            )
        return None
    data = cfg.data.validation_data()
    try:
        source = open_source(data)
    except Exception as err:
        err.add_note("while opening config key 'data.validation'")
        raise
    batches = len(source) // tc.global_batch_size
    if batches < 1:
        raise ConfigError(
            f"config key 'data.validation': {len(source)} pairs, fewer than one global batch "
            f"of {tc.global_batch_size}"
        )
    log.info(
        "validation: %d batches of %d pairs (%d of %d pairs left out), at %d steps",
        batches,
        tc.global_batch_size,
        len(source) - batches * tc.global_batch_size,
        len(source),
        len(tc.validation_steps()),
    )
    return ValidationPairs(data, source)


def device_loss(
    variables: dict,
    batch: dict,
    _rng: None,
    *,
    model: nn.Module,
    loss_beta: float,
    loss_normalization: str,
    param_specs: Any = None,
) -> jax.Array:
    """One global batch's loss from a device's rows (run under `sharding.data_parallel`).

    `variables` {"params", "batch_stats"}: the parameters as `param_specs` (FSDP blocks,
    all-gathered here; default replicated). `_rng`: data_parallel's key slot, None (no
    dropout in evaluation mode). Evaluation-mode forward pass; a replicated float32 scalar.
    """
    params = variables["params"]
    if param_specs is not None:
        params = sharding.gather_params(params, param_specs)
    out = model.apply(
        {"params": params, "batch_stats": variables["batch_stats"]},
        *model_inputs(batch),
        **query_options(batch),
        train=False,
    )
    loss_sum, count, _ = roc_loss_terms(out["pred_nocs"], batch, beta=loss_beta)
    global_count = jax.lax.psum(count, sharding.batch_axes())
    return normalized_loss(loss_sum, count, global_count, loss_normalization)


def make_validation_step(
    *, model: nn.Module, train_cfg: TrainConfig, mesh: jax.sharding.Mesh
) -> Callable[[dict, dict], jax.Array]:
    """The jitted `validation_step(variables, batch) -> loss` over `mesh` (nothing donated).

    `variables` {"params", "batch_stats"} in the train state's layout, `batch` a global batch
    split over every device (sharding.host_to_global)."""
    fsdp = mesh.shape[sharding.FSDP_AXIS] > 1

    def validation_step(variables: dict, batch: dict) -> jax.Array:
        specs = sharding.param_specs(variables["params"], mesh)
        per_device = functools.partial(
            device_loss,
            model=model,
            loss_beta=train_cfg.loss_beta,
            loss_normalization=train_cfg.loss_normalization,
            param_specs=specs if fsdp else None,
        )
        state_specs = {"params": specs, "batch_stats": P()}
        return sharding.data_parallel(per_device, mesh, state_specs=state_specs)(
            variables, batch, None
        )

    return jax.jit(validation_step)


def _variables(state: Any) -> dict:
    return {"params": state.params, "batch_stats": state.batch_stats}


class Validation:
    """The validation loss of a run: its pairs and its step, compiled once (`compile`)."""

    def __init__(
        self,
        pairs: ValidationPairs,
        *,
        model: nn.Module,
        train_cfg: TrainConfig,
        mesh: jax.sharding.Mesh,
    ):
        self.pairs, self._mesh, self._batch_size = pairs, mesh, train_cfg.global_batch_size
        self._step = make_validation_step(model=model, train_cfg=train_cfg, mesh=mesh)
        self._compiled = None

    def compile(self, state_struct: Any, batch_struct: dict) -> float:
        """Lower on the train state's and batch's ShapeDtypeStructs and compile; seconds."""
        start = time.perf_counter()
        self._compiled = self._step.lower(_variables(state_struct), batch_struct).compile()
        return time.perf_counter() - start

    def loss(self, state: Any) -> float:
        """The mean loss of the validation batches under `state`'s params and batch_stats:
        every batch dispatched, then one `host_reads.fetch` of their losses."""
        loader = loader_from_config(
            self.pairs.data,
            self.pairs.source,
            global_batch_size=self._batch_size,
            process_index=jax.process_index(),
            process_count=jax.process_count(),
            num_epochs=1,
            worker_processes=0,
        )
        variables = _variables(state)
        try:
            losses = [
                self._compiled(variables, sharding.host_to_global(batch, self._mesh))
                for batch in loader
            ]
        finally:
            loader.close()
        return float(np.mean(np.asarray(host_reads.fetch(losses), np.float64)))
