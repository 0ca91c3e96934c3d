"""One experiment: its config (model, data, training, mesh) and where configs come from.

Below o2a_jax.train, o2a_jax.inference and o2a_jax.eval, which all read it; a run's files on
disk are o2a_jax.checkpoint's. Light to import (no orbax, no model code run), so command lines
parse their configs before any heavy import.
"""

from __future__ import annotations

import importlib.util
import json
from dataclasses import dataclass, field
from pathlib import Path

from o2a_jax.config import ConfigError, from_dict
from o2a_jax.data.config import DataConfig
from o2a_jax.models.config import ModelConfig
from o2a_jax.run_config import ParallelConfig, TrainConfig


@dataclass(frozen=True)
class ExperimentConfig:
    """One experiment: model, data, training and device mesh (each validated on construction)."""

    model: ModelConfig
    data: DataConfig
    train: TrainConfig
    parallel: ParallelConfig = field(default_factory=ParallelConfig)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Cross-field checks; each part validates itself."""
        parts = (
            ("model", ModelConfig),
            ("data", DataConfig),
            ("train", TrainConfig),
            ("parallel", ParallelConfig),
        )
        for name, cls in parts:
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"config key '{name}': expected a {cls.__name__}")
        if self.train.bn_stats == "global" and self.parallel.mesh["fsdp"] != 1:
            raise ConfigError(
                "config key 'train.bn_stats': 'global' pools BatchNorm statistics over the "
                f"`data` axis only, so it needs parallel.mesh fsdp = 1 (got {self.parallel.mesh})"
            )
        if self.data.query_input == "latents" and self.model.uses_dinov2:
            raise ConfigError(
                "config key 'data.query_input': 'latents' skips the query RGB, which "
                "model.query_features 'vae+dinov2' needs (DINOv2 reads the image): use 'rgb'"
            )


CONFIGS_DIR = Path(__file__).resolve().parents[1] / "configs"
"""The repository's `configs/` folder (experiment modules with a `get_config()`)."""


def load_experiment(spec: str) -> tuple[str, ExperimentConfig]:
    """(name, config) from `spec`: a config module path (with or without `.py`; a relative one
    also from the repository root), a name in `configs/` (the module's `get_config()` builds
    it), or a JSON file of `to_dict(config)`
    (e.g. a run's resolved `config.json`). Raises ConfigError naming what was tried."""
    path = Path(spec)
    if path.suffix == ".json":
        if not path.is_file():
            raise ConfigError(f"--config: no JSON file at {spec!r}")
        return path.stem, experiment_from_dict(json.loads(path.read_text()))
    candidates = [path, path.with_suffix(".py"), CONFIGS_DIR / f"{spec}.py"]
    if not path.is_absolute():  # "configs/NAME" from outside the repository
        candidates.append(CONFIGS_DIR.parent / path.with_suffix(".py"))
    for candidate in candidates:
        if candidate.is_file():
            module_spec = importlib.util.spec_from_file_location(candidate.stem, candidate)
            module = importlib.util.module_from_spec(module_spec)
            module_spec.loader.exec_module(module)
            get_config = getattr(module, "get_config", None)
            if not callable(get_config):
                raise ConfigError(f"--config: {candidate} has no get_config() function")
            cfg = get_config()
            if not isinstance(cfg, ExperimentConfig):
                raise ConfigError(
                    f"--config: {candidate} get_config() returned {type(cfg).__name__}, "
                    "expected an ExperimentConfig"
                )
            return candidate.stem, cfg
    raise ConfigError(
        f"--config: no config module at {spec!r} (tried {[str(c) for c in candidates]})"
    )


SYNTHETIC_RECORD_KEYS = (
    "crop_size", "crop_ratio", "crop_mode", "roc_rule", "max_symmetries", "max_sym_disc_step",
)  # fmt: skip
"""Keys a run's config.json held under data.synthetic before the record settings were the
data config's alone (o2a_jax.data.record_settings); the loader always used data's values."""


def experiment_from_dict(data: dict) -> ExperimentConfig:
    """An ExperimentConfig from its `to_dict` form (a run's config.json), accepting configs
    written before data.synthetic lost its copies of the record settings (dropped)."""
    data = dict(data)
    if isinstance(data.get("data"), dict) and isinstance(data["data"].get("synthetic"), dict):
        synthetic = {
            k: v for k, v in data["data"]["synthetic"].items() if k not in SYNTHETIC_RECORD_KEYS
        }
        data["data"] = {**data["data"], "synthetic": synthetic}
    return from_dict(ExperimentConfig, data)
