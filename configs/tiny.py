"""The CI config: the `tiny` model on 64 x 64 synthetic pairs, a few minutes on a 2-core CPU.

COMMAND: python train.py            (same as: python train.py --config configs/tiny)
"""

from o2a_jax.data.config import DataConfig
from o2a_jax.data.synthetic.config import SyntheticConfig
from o2a_jax.experiment import ExperimentConfig
from o2a_jax.models.config import tiny
from o2a_jax.run_config import TrainConfig

CROP = 64
MAX_SYMMETRIES = 64


def get_config() -> ExperimentConfig:
    synthetic = SyntheticConfig(image_size=128, num_objects=16, max_triangles=800)
    return ExperimentConfig(
        model=tiny(),
        data=DataConfig(crop_size=CROP, max_symmetries=MAX_SYMMETRIES, synthetic=synthetic),
        train=TrainConfig(
            steps=40,
            global_batch_size=8,
            max_lr=1e-3,
            min_lr=1e-5,
            warmup_steps=2,
            log_every=5,
            checkpoint_every=20,
            max_to_keep=2,
        ),
    )
