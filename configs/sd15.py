"""The official full-size One2Any (SD-1.5 VAE encoder + UNet) at 192 x 192: the official recipe.

Against the official scripts (`train.sh`, `train.py`), line by line:
- model: the SD-1.5 VAE encoder (frozen) and UNet, ROE, fusion, decoder at the official widths;
  heads initialised as the official code (fusion trunc_normal 0.02, decoder normal 0.001,
  zero biases; o2a_jax.nn.init).
- length: 20 epochs (`train.sh`; `test.sh` evaluates epoch 18). The paper says 15; the scripts
  are what produced the released model, so 20. Steps = epochs x (pairs // 96), resolved at start
  from the training source and logged (`TrainConfig.for_dataset`). The states at the ends of
  epochs 18 and 20 are kept (`train.keep_epochs`) besides the newest `max_to_keep`.
- batch: 96 pairs per step (8 GPUs x 12). BatchNorm statistics and the per-device losses are
  over each GPU's 12 pairs: on another device count (v4:2x2x1: 24 per chip) the step differs,
  and the start of the run logs how (`TrainConfig.recipe_notes`).
- optimizer: AdamW lr 1e-4, weight decay 0.05, betas (0.9, 0.999), eps 1e-8; the UNet's group
  at 0.01 x lr; no decay on biases, norm parameters and 1-D parameters.
- schedule: the official poly decay lr = max - (max - min) (i / T)^0.9, i = 1, 2, ... (the
  counter is incremented before the lr is computed), T = (epochs // 2) epochs, then min.
  min_lr 1e-6 (the official `train.sh`).
- loss: smooth-L1 (beta 0.1) on masked pixels, minimum over symmetries, each device's mean over
  its own pixels averaged over devices (`train.loss_normalization="official"`, DDP's per-GPU
  losses); BatchNorm statistics per device (DDP without SyncBatchNorm).
Numerics: float32 parameters, bf16 operands and remat (a TPU / 16 GB choice; the official
run used float32 on RTX 4090s: `--set model.dtype=float32 --set model.remat=false` for that).
Point it at shard files for real training:

COMMAND: python train.py --config configs/sd15 --init-from <converted SD-1.5 dir> \
  --set data.source=shards --set data.root=<shard dir> --workdir <run dir>
"""

from o2a_jax.data.config import DataConfig
from o2a_jax.experiment import ExperimentConfig
from o2a_jax.models.config import sd15
from o2a_jax.run_config import TrainConfig

EPOCHS = 20
GLOBAL_BATCH = 96
OFFICIAL_PER_GPU_BATCH = 12
KEEP_EPOCHS = (18, EPOCHS)  # official test.sh evaluates epoch_18_model.ckpt


def get_config() -> ExperimentConfig:
    return ExperimentConfig(
        model=sd15(dtype="bfloat16", remat=True),
        data=DataConfig(crop_size=192),
        train=TrainConfig(
            epochs=EPOCHS,
            global_batch_size=GLOBAL_BATCH,
            max_lr=1e-4,
            min_lr=1e-6,
            weight_decay=0.05,
            unet_lr_scale=0.01,
            loss_normalization="official",
            recipe_device_batch=OFFICIAL_PER_GPU_BATCH,
            log_every=50,
            checkpoint_every=2_000,
            max_to_keep=3,
            keep_epochs=KEEP_EPOCHS,
        ),
    )
