"""The official full-size One2Any (SD-1.5 VAE encoder + UNet) at 192 x 192, paper settings.

Paper: AdamW, lr 1e-4, batch 96 (8 GPUs x 12), 15 epochs. bf16 compute with float32 parameters
and optimizer state, and remat, so batch 12 per device fits a 16 GB accelerator (see
benchmarks/train_step.py). Point it at shard files for real training:

COMMAND: python train.py --config configs/sd15 --init-from <converted SD-1.5 dir> \
  --set data.source=shards --set data.root=<shard dir> --workdir <run dir>
"""

from o2a_jax.data.config import DataConfig
from o2a_jax.data.synthetic.config import SyntheticConfig
from o2a_jax.models.config import sd15
from o2a_jax.train_config import ExperimentConfig, TrainConfig


def get_config() -> ExperimentConfig:
    return ExperimentConfig(
        model=sd15(dtype="bfloat16", remat=True),
        data=DataConfig(crop_size=192, synthetic=SyntheticConfig(crop_size=192)),
        train=TrainConfig(
            steps=150_000,
            global_batch_size=96,
            max_lr=1e-4,
            min_lr=1e-6,
            log_every=50,
            checkpoint_every=2_000,
            max_to_keep=3,
        ),
    )
