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

from ..checkpoint import (
    CHECKPOINTS_DIR,
    CONFIG_FILE,
    CheckpointError,
    checkpoints_dir,
    restore_variables,
)
from ..config import from_dict
from ..convert.checkpoint import (
    CONFIG_ITEM,
    VARIABLES_ITEM,
    flatten_variables,
    is_converted,
    load_converted,
    variable_mismatches,
)
from ..experiment import ExperimentConfig, experiment_from_dict, load_experiment
from ..models import structure
from ..models.config import ModelConfig
from ..models.one2any import One2Any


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
    return structure.abstract_variables(One2Any(config), image_size)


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


def _load_workdir(path: Path, model_config: ModelConfig | None) -> LoadedModel:
    try:
        saved = restore_variables(path)
    except CheckpointError as err:
        raise FileNotFoundError(str(err)) from err
    experiment = experiment_from_dict(saved.config)
    config = model_config if model_config is not None else experiment.model
    variables = dict(saved.variables)
    _check_against(variables, config, str(saved.directory))
    if not variables["batch_stats"]:
        variables.pop("batch_stats")
    run = saved.directory.parent.parent
    return LoadedModel(
        One2Any(config), variables, config, experiment, f"train work dir {run} step {saved.step}",
        saved.step,
    )  # fmt: skip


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
    if checkpoints_dir(path) is None:
        raise FileNotFoundError(
            f"checkpoint: {path} is neither a converted checkpoint ({VARIABLES_ITEM}/ + "
            f"{CONFIG_ITEM}/) nor a train.py work directory ({CHECKPOINTS_DIR}/ + "
            f"{CONFIG_FILE})"
        )
    return _load_workdir(path, model_config)


def load_experiment_config(spec: str | Path) -> ExperimentConfig:
    """An ExperimentConfig from `configs/<name>.py` (its `get_config()`) or a config JSON
    (`o2a_jax.experiment.load_experiment`; ConfigError when it cannot be built)."""
    return load_experiment(str(spec))[1]
