"""A mid-size model for CPU benchmarks and short learning runs: `parity_tiny_a` widths at 64 x 64.

COMMAND: python train.py --config configs/mid
"""

import dataclasses

from configs.tiny import get_config as tiny_config
from o2a_jax.experiment import ExperimentConfig
from o2a_jax.models.config import parity_tiny_a


def get_config() -> ExperimentConfig:
    cfg = tiny_config()
    return dataclasses.replace(
        cfg,
        model=parity_tiny_a(),
        train=dataclasses.replace(cfg.train, steps=200, log_every=10, checkpoint_every=50),
    )
