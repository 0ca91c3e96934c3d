"""Load a model for inference: a `train.py` work directory (its latest step) or a converted one.

`load_model(path, model_config=None)` accepts
* a converted checkpoint (`o2a_jax.convert.checkpoint.save_converted`: `variables/` + `config/`);
* a `train.py` work directory (`config.json` + `checkpoints/<step>/`), or its `checkpoints/`
  folder: the latest complete step's params and batch_stats are used.

The model config comes from the checkpoint unless `model_config` is given; then the saved
variables must match it exactly, and a mismatch raises ValueError naming the first mismatched
parameter with both shapes (then every other one). Nothing is ever re-initialised.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from ..config import from_dict
from ..convert.checkpoint import (
    CONFIG_ITEM,
    VARIABLES_ITEM,
    flatten_variables,
    is_converted,
    load_converted,
    variable_mismatches,
)
from ..models.config import ModelConfig
from ..models.one2any import One2Any
from ..train_config import ExperimentConfig, load_experiment

TRAIN_CHECKPOINTS = "checkpoints"
TRAIN_CONFIG = "config.json"


@dataclass(frozen=True)
class LoadedModel:
    """A model ready for `model.apply(variables, ...)`.

    experiment: the training run's full config (work directories only), else None.
    description: where the weights came from (for reports); step: the training step or None.
    """

    model: One2Any
    variables: dict[str, Any]
    model_config: ModelConfig
    experiment: ExperimentConfig | None
    description: str
    step: int | None


def abstract_variables(config: ModelConfig, image_size: int = 64) -> dict[str, Any]:
    """ShapeDtypeStructs of {"params", "batch_stats"} of `One2Any(config)` (no computation).

    Traced once per (config, image_size); each call returns a new top-level dict.
    """
    return dict(_abstract_variables(config, image_size))


@functools.cache
def _abstract_variables(config: ModelConfig, image_size: int) -> dict[str, Any]:
    model = One2Any(config)
    query = jax.ShapeDtypeStruct((1, image_size, image_size, 3), jnp.float32)
    ref = jax.ShapeDtypeStruct((1, image_size, image_size, 7), jnp.float32)
    shapes = jax.eval_shape(
        lambda r, q, c: model.init(r, q, c, train=False), jax.random.key(0), query, ref
    )
    return {"params": shapes["params"], "batch_stats": shapes.get("batch_stats", {})}


def random_variables(config: ModelConfig, *, seed: int = 0, std: float = 0.05) -> dict[str, Any]:
    """Random numpy {"params", "batch_stats"} with the exact tree of `One2Any(config)`.

    Weights ~ N(0, std^2), BatchNorm means 0 and variances 1. Drawn from the abstract tree
    (no compiled init, which takes minutes on a small CPU): for benchmarks and pipeline tests,
    where the values of dense fp32 weights do not matter.
    """
    rng = np.random.default_rng(seed)

    def leaf(path, struct):
        name = str(getattr(path[-1], "key", path[-1]))
        if name == "var":
            return np.ones(struct.shape, struct.dtype)
        if name == "mean":
            return np.zeros(struct.shape, struct.dtype)
        values = rng.standard_normal(struct.shape, dtype=np.float32) * np.float32(std)
        return values.astype(struct.dtype)

    return jax.tree_util.tree_map_with_path(leaf, abstract_variables(config))


def _checkpoints_dir(path: Path) -> Path | None:
    if (path / TRAIN_CHECKPOINTS).is_dir():
        return path / TRAIN_CHECKPOINTS
    if path.name == TRAIN_CHECKPOINTS and path.is_dir():
        return path
    return None


def _check_against(saved: dict[str, Any], config: ModelConfig, where: str) -> None:
    wanted = abstract_variables(config)
    if not wanted["batch_stats"]:
        wanted.pop("batch_stats")
    saved = {k: v for k, v in saved.items() if k in ("params", "batch_stats") and v}
    problems = variable_mismatches(flatten_variables(saved), flatten_variables(wanted))
    if problems:
        raise ValueError(
            f"checkpoint {where} does not match the model config; first mismatch: {problems[0]}"
            + "".join(f"\n  {p}" for p in problems[1:])
        )


def _load_workdir(ckpt_dir: Path, model_config: ModelConfig | None) -> LoadedModel:
    manager = ocp.CheckpointManager(
        ckpt_dir,
        item_names=("state", "config"),
        item_handlers={
            "state": ocp.PyTreeCheckpointHandler(),
            "config": ocp.JsonCheckpointHandler(),
        },
    )
    try:
        step = manager.latest_step()
        if step is None:
            raise FileNotFoundError(f"checkpoint: no complete training step under {ckpt_dir}")
        # Only params and batch_stats are read (partial restore): the optimizer moments are
        # twice the parameters (7 GB for sd15). They go onto this process's first device
        # whatever mesh saved them (a run on 8 devices evaluated by a 1-device process).
        saved = manager.item_metadata(step)["state"]
        saved = getattr(saved, "tree", saved)["train"]
        wanted = {"train": {k: saved[k] for k in ("params", "batch_stats") if saved.get(k)}}
        device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        target = jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device), wanted
        )
        out = manager.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.PyTreeRestore(
                    item=target,
                    restore_args=jax.tree.map(
                        lambda _: ocp.ArrayRestoreArgs(sharding=device), target
                    ),
                    partial_restore=True,
                ),
                config=ocp.args.JsonRestore(),
            ),
        )
    finally:
        manager.close()
    train_state = out["state"]["train"]
    experiment = from_dict(ExperimentConfig, dict(out["config"]))
    config = model_config if model_config is not None else experiment.model
    variables = {
        "params": jax.tree.map(np.asarray, train_state["params"]),
        "batch_stats": jax.tree.map(np.asarray, train_state.get("batch_stats") or {}),
    }
    where = f"{ckpt_dir}/{step}"
    _check_against(variables, config, where)
    if not variables["batch_stats"]:
        variables.pop("batch_stats")
    return LoadedModel(
        One2Any(config),
        variables,
        config,
        experiment,
        f"train work dir {ckpt_dir.parent} step {step}",
        int(step),
    )


def load_model(path: str | Path, model_config: ModelConfig | None = None) -> LoadedModel:
    """The model and variables stored at `path` (see module docstring).

    Raises:
      FileNotFoundError: `path` does not exist or holds neither checkpoint kind (the message
        says what was expected).
      ValueError: the variables do not match `model_config` (first mismatch named).
    """
    path = Path(path).absolute()
    if not path.exists():
        raise FileNotFoundError(
            f"checkpoint: {path} does not exist (expected a train.py work directory or a "
            "converted checkpoint; run `python train.py` to make the default ./workdir/tiny)"
        )
    if is_converted(path):
        if model_config is None:
            saved = load_converted(path)
            config = from_dict(ModelConfig, saved.config)
            _check_against(saved.variables, config, str(path))
            variables = saved.variables
        else:
            config = model_config
            wanted = abstract_variables(config)
            if not wanted["batch_stats"]:
                wanted.pop("batch_stats")
            variables = load_converted(path, wanted).variables
        return LoadedModel(
            One2Any(config), dict(variables), config, None, f"converted checkpoint {path}", None
        )
    ckpt_dir = _checkpoints_dir(path)
    if ckpt_dir is None:
        raise FileNotFoundError(
            f"checkpoint: {path} is neither a converted checkpoint ({VARIABLES_ITEM}/ + "
            f"{CONFIG_ITEM}/) nor a train.py work directory ({TRAIN_CHECKPOINTS}/ + "
            f"{TRAIN_CONFIG})"
        )
    return _load_workdir(ckpt_dir, model_config)


def load_experiment_config(spec: str | Path) -> ExperimentConfig:
    """An ExperimentConfig from `configs/<name>.py` (its `get_config()`) or a config JSON
    (`o2a_jax.train_config.load_experiment`; ConfigError when it cannot be built)."""
    return load_experiment(str(spec))[1]
